"""Command-line pieces every trainer shares: one-line errors with exit code 2, checked argument types, the
run directory's lock, the memory a run needs, and Ctrl-C.

Every trainer and sub-command follows one convention: a bad value is reported as a single line
``PROG: error: MESSAGE`` on stderr, exit code 2 (argparse's own code for usage errors), with no usage
block and no traceback, and nothing is written. Errors found after parsing (an env constructor's
``ValueError``, a bad run directory, a run that would not fit in memory, a run directory another process
is writing) go through :func:`fail` so they look the same. Ctrl-C ends a trainer with one line naming its
last checkpoint and the command that resumes it, exit code 130 (:func:`entry`).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import shlex
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import NoReturn

import torch
import yaml

from trainers import rundir

SEED_MAX = 2**31 - 1
INTERRUPTED = 130  # the exit code of a process ended by Ctrl-C (128 + SIGINT), as shells report it


def fail(prog: str, message: str) -> NoReturn:
    """Print ``prog: error: message`` (one line) to stderr and exit with code 2."""
    print(f"{prog}: error: {' '.join(str(message).split())}", file=sys.stderr)
    raise SystemExit(2)


class OneLineParser(argparse.ArgumentParser):
    """argparse whose ``--help`` shows every default and whose errors are one line with exit code 2."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", argparse.ArgumentDefaultsHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message):
        fail(self.prog, message)


def _checked(text: str, cast: Callable[[str], float], ok: Callable[[float], bool], expected: str):
    """``cast(text)`` if it parses and passes ``ok``; else an ``ArgumentTypeError`` naming ``expected``."""
    try:
        value = cast(text)
    except (ValueError, OverflowError):
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
    if not ok(value):
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An argparse type: an integer > 0."""
    return _checked(text, int, lambda v: v > 0, "a positive integer")


def non_negative_int(text: str) -> int:
    """An argparse type: an integer >= 0."""
    return _checked(text, int, lambda v: v >= 0, "an integer >= 0")


def positive_float(text: str) -> float:
    """An argparse type: a finite number > 0."""
    return _checked(text, float, lambda v: math.isfinite(v) and v > 0, "a finite number > 0")


def non_negative_float(text: str) -> float:
    """An argparse type: a finite number >= 0."""
    return _checked(text, float, lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0")


def unit_float(text: str) -> float:
    """An argparse type: a number in [0, 1]."""
    return _checked(text, float, lambda v: 0.0 <= v <= 1.0, "a number in [0, 1]")


def max_threads() -> int:
    """The most torch threads a run may ask for: the machine's CPU count (more only oversubscribes it, and
    OpenMP aborts the process at a few thousand)."""
    return os.cpu_count() or 1


def thread_count(text: str) -> int:
    """An argparse type: a thread count in [0, the machine's CPU count] (0: the default thread rule)."""
    return _checked(text, int, lambda v: 0 <= v <= max_threads(),
                    f"an integer in [0, {max_threads()}] (0: the default; at most this machine's CPU count)")


def seed_int(text: str) -> int:
    """An argparse type: a seed in [0, 2**31 - 1] (every generator of a run is derived from it)."""
    return _checked(text, int, lambda v: 0 <= v <= SEED_MAX, f"a seed in [0, {SEED_MAX}]")


def check_device(name: str) -> str:
    """``name`` if it is a torch device this machine has; otherwise ``ValueError`` saying what is missing."""
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise ValueError(f"expected a torch device such as cpu or cuda, got {name!r}") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {name!r} asked for, but CUDA is not available on this machine")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"device {name!r} asked for, but this machine has {torch.cuda.device_count()} GPU(s)")
    elif device.type == "mps":
        if not torch.backends.mps.is_available():
            raise ValueError(f"device {name!r} asked for, but MPS is not available on this machine")
    elif device.type != "cpu":
        raise ValueError(f"expected a device of type cpu, cuda or mps, got {name!r}")
    return name


def device_arg(text: str) -> str:
    """An argparse type: a torch device this machine has (``cuda`` on a CPU-only machine is refused)."""
    try:
        return check_device(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def yaml_file(text: str) -> dict:
    """An argparse type: a readable YAML file holding a mapping, returned as a dict."""
    try:
        with open(text) as f:
            data = yaml.safe_load(f)
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"cannot read {text!r}: {exc.strerror or exc}") from None
    except yaml.YAMLError as exc:
        where = getattr(exc, "problem_mark", None)
        at = f" at line {where.line + 1}" if where is not None else ""
        raise argparse.ArgumentTypeError(f"{text!r} is not valid YAML{at}") from None
    if not isinstance(data, dict):
        raise argparse.ArgumentTypeError(f"{text!r} must hold a mapping of config keys, got {type(data).__name__}")
    return data


def writable_dir(path: Path | str, prog: str) -> Path:
    """Create ``path`` and check it can be written; otherwise exit with a one-line ``prog: error`` (code 2)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        fail(prog, f"--out {str(path)!r} is a file, expected a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        fail(prog, f"cannot write to --out {str(path)!r}: {exc.strerror or exc}")
    try:
        rundir.check_writable(path, "--out")
    except rundir.RunError as exc:
        fail(prog, f"cannot write to {exc}")
    return path


def distinct_seeds(seeds: list[int], prog: str) -> list[int]:
    """``--seeds`` in increasing order; a seed given twice exits with a one-line ``prog: error`` (code 2)."""
    twice = sorted({k for k in seeds if seeds.count(k) > 1})
    if twice:
        fail(prog, f"--seeds {' '.join(map(str, seeds))}: seed {twice[0]} appears twice; expected distinct seeds")
    return sorted(seeds)


# ---------------------------------------------------------------------------------------------------
# A flag's value in a file: the schema its argparse type stands for
# ---------------------------------------------------------------------------------------------------
def value_spec(kind: Callable | None, default=None, choices=None, nargs=None) -> rundir.Spec:
    """The :class:`trainers.rundir.Spec` of a flag's value in a config file: what the flag's argparse ``kind``
    (one of the types above, ``int``, ``float`` or ``str``), its ``choices`` and ``nargs`` accept, as a value
    (a number stays a number: a file is never turned into command-line words). A default of ``None`` makes
    ``null`` allowed; a bool default is a bool."""
    if choices is not None:
        return rundir.OneOf(*choices)
    if isinstance(default, bool):
        return rundir.Bool()
    spec = {seed_int: rundir.Int(0, SEED_MAX), positive_int: rundir.Int(1), non_negative_int: rundir.Int(0),
            thread_count: rundir.Int(0, max_threads()), unit_float: rundir.Float(0, 1),
            positive_float: rundir.Float(0, lo_open=True), non_negative_float: rundir.Float(0),
            device_arg: rundir.Str(check=check_device, expected="a torch device"), int: rundir.Int(),
            float: rundir.Float()}.get(kind, rundir.Str())
    if nargs in ("+", "*") or isinstance(default, list):
        spec = rundir.ListOf(spec, min_len=0 if nargs == "*" else 1)
    elif isinstance(nargs, int):
        spec = rundir.ListOf(spec, nargs, nargs)
    return rundir.Nullable(spec) if default is None else spec


def parser_schema(parser: argparse.ArgumentParser, keys, overrides: dict | None = None,
                  name: str | None = None) -> rundir.Record:
    """A :class:`trainers.rundir.Record` of the flags ``keys`` of ``parser`` (their ``dest``), each as
    :func:`value_spec` reads its action, or as ``overrides`` declares it (a range the flag checks later)."""
    actions = {a.dest: a for a in parser._actions}
    overrides = overrides or {}
    return rundir.Record({k: overrides[k] if k in overrides else value_spec(
        actions[k].type, actions[k].default, actions[k].choices, actions[k].nargs) for k in keys}, name=name)


# ---------------------------------------------------------------------------------------------------
# One writer per run directory
# ---------------------------------------------------------------------------------------------------
@contextlib.contextmanager
def hold(prog: str, *paths: Path | str) -> Iterator[list[rundir.RunLock]]:
    """Hold the lock (:class:`trainers.rundir.RunLock`) of every run directory in ``paths``, in order, until
    the block ends however it ends; a directory another process writes exits at once with one line naming its
    pid (code 2), the locks taken before it released."""
    with contextlib.ExitStack() as stack:
        locks = []
        for path in paths:
            try:
                locks.append(stack.enter_context(rundir.RunLock(path)))
            except rundir.RunError as exc:
                fail(prog, exc)
        yield locks


# ---------------------------------------------------------------------------------------------------
# The memory a run needs, against what the machine has
# ---------------------------------------------------------------------------------------------------
def _cgroup_room() -> int | None:
    """Bytes left under this process's cgroup (v2) memory limit, if it has one."""
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit == "max":
            return None
        return int(limit) - int(Path("/sys/fs/cgroup/memory.current").read_text())
    except (OSError, ValueError):
        return None


def available_memory() -> int | None:
    """Bytes a run can still allocate: ``MemAvailable`` of /proc/meminfo (else the physical memory), less
    where a cgroup limit leaves less; ``None`` where neither can be read."""
    have = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                have = int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    if have is None:
        try:
            have = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            return None
    room = _cgroup_room()
    return have if room is None else min(have, max(room, 0))


def size_text(n: float) -> str:
    """Bytes as people read them: 1.5 GB, 12 TB (powers of 1000)."""
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if n < 1000 or unit == "PB":
            return f"{n:.3g} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1000
    return f"{n:.3g} PB"


def check_memory(parts: dict[str, float], available: int | None = None) -> None:
    """``ValueError`` (one line) when a run needs more memory than the machine has available.

    ``parts``: what the run holds, each named by the counts it comes from ("the particle clouds: num_envs
    1024 x num_particles 500 x 2 values x 4 bytes x 16 (the filter's step)") -> its bytes. The estimate is
    a floor (a run needs at least this much), so only a run that cannot fit is refused, before anything is
    written, instead of failing in the allocator after its config or its training. ``available`` defaults to
    :func:`available_memory`.
    """
    have = available_memory() if available is None else available
    need = sum(parts.values())
    if have is None or need <= have:
        return
    biggest = max(parts, key=parts.get)
    raise ValueError(f"the run needs at least {size_text(need)} of memory, more than the {size_text(have)} "
                     f"available on this machine; the most is {biggest} = {size_text(parts[biggest])}: "
                     "lower those counts")


# ---------------------------------------------------------------------------------------------------
# Ctrl-C
# ---------------------------------------------------------------------------------------------------
class Interrupted(KeyboardInterrupt):
    """Ctrl-C during a run, carrying the one line that says where the run stopped and how to continue it.

    A ``KeyboardInterrupt`` still: whoever called the trainer's ``main`` in-process (a sweep) stops as
    Ctrl-C stops it; only :func:`entry`, the ``python -m`` entry point, turns it into its line and code 130.
    """


def interrupted(prog: str, run: Path | str, resume: list[str] | None = None,
                runs: list[Path] | None = None) -> Interrupted:
    """The :class:`Interrupted` of a run in ``run`` stopped by Ctrl-C: it names the last checkpoint written
    (of each run directory in ``runs``, default ``[run]``) and the command that resumes from it (``resume``:
    its arguments, default ``--resume RUN``), or says that none was written yet, so there is nothing to resume."""
    run = Path(run)
    runs = [Path(r) for r in runs] if runs else [run]
    command = f"{prog} {shlex.join(resume if resume is not None else ['--resume', str(run)])}"
    latest = [next((r / n for n in (rundir.CHECKPOINT, rundir.PREVIOUS) if (r / n).is_file()), None) for r in runs]
    if resume is None and None in latest:
        return Interrupted(f"stopped before the first checkpoint of {runs[latest.index(None)]} was written, so "
                           "there is nothing to resume; run the same command with --overwrite to start it again")
    if None in latest:
        where = f"the runs in {run} keep the checkpoints they wrote"
    elif len(latest) == 1:
        where = f"the last checkpoint is {latest[0]}"
    else:
        where = f"the last checkpoints are {latest[0]} and {len(latest) - 1} more"
    return Interrupted(f"stopped; {where}; continue with: {command}")


def entry(main: Callable[[], object], prog: str) -> None:
    """Run a trainer's ``main()`` as its ``python -m`` entry point: Ctrl-C ends it with one line on stderr
    (``prog: interrupted: ...``, naming the last checkpoint and the resume command when the run got that
    far) and exit code 130, never a traceback."""
    try:
        main()
    except KeyboardInterrupt as exc:
        message = str(exc) if isinstance(exc, Interrupted) and str(exc) else "stopped"
        print(f"{prog}: interrupted: {' '.join(message.split())}", file=sys.stderr, flush=True)
        raise SystemExit(INTERRUPTED) from None
