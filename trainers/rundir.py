"""A run directory: its config, atomic writes, checkpoints as data, one writer, and every RNG captured for exact resume.

A run directory holds ``config.json`` (written when the run starts), the files the trainer writes
(``metrics.json`` last: its presence marks a finished run) and ``checkpoint.pt`` with the previous
checkpoint kept beside it as ``checkpoint.prev.pt``. Every write goes to a temporary file first and is
moved into place with ``os.replace``, so an interrupted write never leaves a half-written file; the
temporary files a killed writer leaves behind are deleted by the next one (:func:`remove_stale_temps`).

One process writes a run directory at a time: it holds the directory's :class:`RunLock` (an OS lock on a
file inside it, naming the holder's pid) from before ``config.json`` is written until after ``metrics.json``;
a second writer, or a resume of a run that is still going, is refused at once, naming that pid.

Checkpoints are data: nested dicts and lists of tensors, numbers, strings, booleans and ``None``,
saved with ``torch.save`` and loaded with ``torch.load(weights_only=True)``, which refuses anything
that would run code when loaded. A checkpoint records the config it was written under; resuming a
run whose ``config.json`` was edited since is refused, naming the key.

Every file a trainer reads back is checked against the trainer's declared schema (:class:`Spec` and its
kinds: :class:`Record`, :class:`Int`, :class:`Float`, :class:`OneOf`, :class:`Tensor`, ...) before anything
uses it: a missing key, a value of the wrong type or out of range, or another trainer's directory is one
line naming the file, the key and what was expected (:func:`validate`).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import pickle
import random
import re
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

try:
    import fcntl
except ImportError:  # Windows: no advisory locks, every run counts only itself
    fcntl = None

CONFIG = "config.json"
METRICS = "metrics.json"
CHECKPOINT = "checkpoint.pt"
PREVIOUS = "checkpoint.prev.pt"
LOCK = ".torchpf-run.lock"  # the one-writer lock of a run directory (RunLock); it holds the writer's pid
TEMP = re.compile(r"^\..+\.(\d+)\.tmp$")  # a temporary file of a write in progress: .<name>.<pid>.tmp
PROCESS_START = time.time()  # a temporary file older than this process is no write of a live run's


class RunError(ValueError):
    """A run directory or one of its files is unusable; the message is one line naming the file."""


class RunBusy(RunError):
    """Another live process writes the run directory (it holds the directory's :class:`RunLock`)."""


# ---------------------------------------------------------------------------------------------------
# Atomic files
# ---------------------------------------------------------------------------------------------------
def temp_path(path: Path) -> Path:
    """Where a write of ``path`` goes first: ``.<name>.<pid>.tmp`` beside it (:data:`TEMP`)."""
    path = Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def replace_from_temp(path: Path, write: Callable[[Path], Any],
                      before_replace: Callable[[], Any] | None = None) -> None:
    """``write(tmp)`` to :func:`temp_path`, then (after ``before_replace()``, if given) ``os.replace`` it onto
    ``path``; the temporary file is deleted however this ends."""
    tmp = temp_path(path)
    try:
        write(tmp)
        if before_replace is not None:
            before_replace()
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


_replace_from_temp = replace_from_temp  # the name it had first


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and ``os.replace``."""
    _replace_from_temp(path, lambda tmp: tmp.write_text(text))


def json_ready(obj: Any) -> Any:
    """``obj`` with every NaN or infinite float replaced by ``None``: JSON has no such numbers, and an
    undefined value (an interval over one seed, a CV of a zero mean) is written as ``null``, never as text
    that other JSON readers refuse."""
    if isinstance(obj, float):
        return obj if obj == obj and obj not in (float("inf"), float("-inf")) else None
    if isinstance(obj, dict):
        return {k: json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    return obj


def write_json(path: Path, obj: Any) -> None:
    """``obj`` as JSON, atomically; NaN and infinities become ``null`` (:func:`json_ready`)."""
    atomic_write_text(path, json.dumps(json_ready(obj), indent=1, allow_nan=False) + "\n")


def read_json(path: Path) -> Any:
    """The JSON in ``path``; ``RunError`` naming the file if it is missing, empty, truncated or not JSON."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise RunError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RunError(f"{path}: cannot be read ({exc})") from None
    if not text.strip():
        raise RunError(f"{path}: the file is empty")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise RunError(f"{path}: not valid JSON (truncated or corrupt: {exc.msg} at line {exc.lineno})") from None


def save_tensors(path: Path, obj: Any) -> None:
    """``torch.save`` of a data-only object (tensors, numbers, str, bool, None in dicts/lists), atomically."""
    _replace_from_temp(path, lambda tmp: torch.save(obj, tmp))


def load_tensors(path: Path, map_location=None) -> Any:
    """Load a file written by :func:`save_tensors` with ``weights_only=True``; ``RunError`` naming the file
    if it is missing, empty, truncated, not a torch file, or holds anything but data. The messages are our
    own: none repeats torch's advice to load the file without ``weights_only`` (that would run its code)."""
    path = Path(path)
    if not path.is_file():
        raise RunError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise RunError(f"{path}: the file is empty")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        found = re.search(r"GLOBAL ([\w.]{1,80})", str(exc))
        what = f"a Python object ({found.group(1)})" if found else "a Python object"
        raise RunError(f"{path}: refused: it holds {what}, not only tensors and plain values; loading it could run "
                       "code, and no checkpoint of this project holds one (do not load it another way)") from None
    except Exception as exc:  # garbage bytes fail inside the unpickler in many ways (IndexError, struct.error...)
        lines = [ln for ln in str(exc).strip().splitlines() if ln.strip() and "weights_only" not in ln]
        first = lines[0].strip()[:200] if lines else type(exc).__name__
        raise RunError(f"{path}: not a readable checkpoint (truncated or corrupt: {first})") from None


# ---------------------------------------------------------------------------------------------------
# One writer: the run directory's lock, stale temporary files, a directory this process can write
# ---------------------------------------------------------------------------------------------------
def _alive(pid: int) -> bool:
    """Whether a process ``pid`` exists (one of another user's counts: it cannot be signalled, but it is there)."""
    if pid <= 0 or os.name == "nt":  # pid 0 or less would name process groups; Windows has no signal 0
        return pid > 0
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except (OverflowError, OSError):
        return False
    return True


def remove_stale_temps(directory: Path | str) -> list[Path]:
    """Delete the temporary files (:data:`TEMP`, ``.<name>.<pid>.tmp``) in ``directory`` that no live write
    owns: their pid is no live process, or they are older than this process (the pid was reused). Called
    with the directory's lock held, so no writer of this run can be using them. Returns what was deleted."""
    removed = []
    try:
        entries = list(Path(directory).iterdir())
    except OSError:
        return removed
    for path in entries:
        found = TEMP.match(path.name)
        if found is None:
            continue
        try:
            info = path.lstat()
        except OSError:
            continue
        if not _alive(int(found.group(1))) or info.st_mtime < PROCESS_START:
            try:
                path.unlink()
                removed.append(path)
            except OSError:
                pass
    return removed


def check_writable(directory: Path | str, what: str = "") -> None:
    """``RunError`` naming ``directory`` unless this process may create, write and delete a file in it (the
    permission bits, then a real write of a temporary file: a read-only mount or a full disk shows only then)."""
    directory = Path(directory)
    label = f"{what} {str(directory)!r}" if what else str(directory)
    if not os.access(directory, os.W_OK | os.X_OK):
        raise RunError(f"{label}: read-only for this user (a run writes its checkpoints there)")
    probe = temp_path(directory / "write-test")  # .write-test.<pid>.tmp: a stale one is removed as any other
    try:
        with open(probe, "x") as f:
            f.write("ok")
        probe.unlink()
    except OSError as exc:
        with contextlib.suppress(OSError):
            probe.unlink(missing_ok=True)
        raise RunError(f"{label}: cannot be written ({exc.strerror or exc})") from None


def _lock_holder(fd: int, wait: float = 1.0) -> str:
    """The pid the lock's holder wrote into it; a holder that has just taken the lock may not have written it
    yet, so the file is read again for up to ``wait`` seconds."""
    deadline = time.monotonic() + wait
    while True:
        try:
            text = os.pread(fd, 32, 0).decode(errors="replace").strip()
        except OSError:
            text = ""
        if text.isdigit() or time.monotonic() >= deadline:
            return f"pid {text}" if text.isdigit() else "pid unknown"
        time.sleep(0.01)


class RunLock:
    """The one writer of a run directory, for the run's whole life: ``with RunLock(path): ...``.

    An exclusive ``fcntl.flock`` on ``DIR/.torchpf-run.lock`` (:data:`LOCK`), taken without waiting: when
    another process holds it, :meth:`acquire` raises :class:`RunBusy` naming that process's pid (the holder
    writes its pid into the file). The system drops a lock when its process ends, however it ends: a killed
    run's file stays behind unlocked and the next writer takes it over. :meth:`release` deletes the file, then
    unlocks; a writer that opened the file just before it was deleted finds that the path no longer names its
    file and opens it again, so two processes never both hold the lock. Taking the lock also deletes the
    temporary files that dead writers left (:func:`remove_stale_temps`). The lock is no file in a shared
    place: it lives in the run directory, created with this user's rights, and symlinks are not followed.
    Without ``fcntl`` (Windows) nothing is locked.
    """

    def __init__(self, directory: Path | str):
        self.directory = Path(directory)
        self.path = self.directory / LOCK
        self._fd: int | None = None

    def __repr__(self) -> str:
        return f"RunLock({str(self.directory)!r}, held={self.held})"

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def acquire(self) -> RunLock:
        if self._fd is not None or fcntl is None:
            return self
        flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            for _ in range(100):
                fd = os.open(self.path, flags, 0o644)
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    holder = _lock_holder(fd)
                    os.close(fd)
                    raise RunBusy(f"{self.directory}: another process ({holder}) is writing this run directory "
                                  f"(it holds {self.path}); wait for it to end, or stop it, and try again") from None
                except BaseException:
                    os.close(fd)
                    raise
                try:
                    mine = os.path.samestat(os.fstat(fd), os.lstat(self.path))
                except FileNotFoundError:
                    mine = False
                if mine:
                    os.ftruncate(fd, 0)
                    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
                    self._fd = fd
                    remove_stale_temps(self.directory)
                    return self
                os.close(fd)  # its holder deleted it between our open and our lock: open the new one
        except OSError as exc:
            raise RunError(f"{self.path}: cannot take the run directory's lock ({exc.strerror or exc})") from None
        raise RunBusy(f"{self.path}: the lock file keeps being replaced; is another run starting here?")

    def release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is None:
            return
        try:
            if os.path.samestat(os.fstat(fd), os.lstat(self.path)):
                os.unlink(self.path)
        except OSError:
            pass
        finally:
            os.close(fd)


def holds_files(directory: Path | str) -> bool:
    """Whether ``directory`` holds anything besides its lock file (:data:`LOCK`)."""
    return any(p.name != LOCK for p in Path(directory).iterdir())


# ---------------------------------------------------------------------------------------------------
# Seeding, threads and RNG state
# ---------------------------------------------------------------------------------------------------
def seed_everything(seed: int) -> None:
    """Seed torch's, NumPy's and Python's global generators."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002
    random.seed(seed)


THREADS_RECHECK_S = 0.5  # how often a run with the default thread rule re-counts the runs sharing the machine


LOCK_TABLE = Path("/proc/locks")  # Linux: every flock on the machine, with its holder's pid and the file's inode
_RUN_LOCK_FILES: dict[tuple[int, int], str | None] = {}  # (pid, inode) -> the run lock's path, or None: not one


def _run_lock_file(pid: int, inode: int) -> str | None:
    """The path of the run lock (:data:`LOCK`) with this inode that process ``pid`` has open, if any."""
    key = (pid, inode)
    if key not in _RUN_LOCK_FILES:
        if len(_RUN_LOCK_FILES) > 4096:
            _RUN_LOCK_FILES.clear()
        found = None
        fds = Path(f"/proc/{pid}/fd")
        try:
            for fd in os.listdir(fds):
                try:
                    target = os.readlink(fds / fd)
                    if os.path.basename(target) == LOCK and os.stat(fds / fd).st_ino == inode:
                        found = target
                        break
                except OSError:
                    continue
        except OSError:  # gone, or another user's process: not one this user can see
            return None
        _RUN_LOCK_FILES[key] = found
    return _RUN_LOCK_FILES[key]


def run_holders(scope: Path | str | None = None) -> set[int]:
    """The pids of the processes that hold a run directory's lock (:class:`RunLock`) now, from the system's
    lock table: each exclusive flock there whose file, open in its holder, is a run lock (within ``scope``
    only, if given). Empty where there is no such table (not Linux)."""
    try:
        table = LOCK_TABLE.read_text()
    except OSError:
        return set()
    under = None if scope is None else os.path.realpath(scope).rstrip(os.sep) + os.sep
    holders: set[int] = set()
    for line in table.splitlines():
        parts = line.split()  # "1: FLOCK  ADVISORY  WRITE 10744 fe:00:2146484 0 EOF" (a waiter: "1: -> FLOCK ...")
        if len(parts) < 6 or parts[1] != "FLOCK" or parts[3] != "WRITE":
            continue
        try:
            pid, inode = int(parts[4]), int(parts[5].rsplit(":", 1)[1])
        except ValueError:
            continue
        if pid in holders:
            continue
        path = _run_lock_file(pid, inode)
        if path is not None and (under is None or path.startswith(under)):
            holders.add(pid)
    return holders


class CoreShare:
    """The default thread rule (``threads: 0``): a run uses its even share of the cores, re-counted as runs come and go.

    The runs are the processes holding a run directory's lock (:class:`RunLock`, which every run of the
    trainers holds for its whole life), counted from the system's lock table (:func:`run_holders`); a
    process counts once however many run directories it holds, and this process always counts. No file is
    kept anywhere else for this. :meth:`poll` sets ``max(1, cores // runs)`` threads, where ``cores``
    defaults to torch's own thread count at the start (the cores the process may use, or
    ``OMP_NUM_THREADS``): a run alone keeps torch's default, runs started together split the cores instead
    of each spinning ``cores`` threads on them. ``threads > 0`` sets that many threads and keeps them (the
    run still counts for the others). Where the lock table cannot be read (not Linux), and for other users'
    runs whose open files this user may not see, a run counts only the runs it sees. ``scope`` counts only
    runs whose directory lies under it (for tests). :meth:`close` restores the thread count found at the
    start. The thread count does not change a run's results.
    """

    def __init__(self, threads: int = 0, recheck_s: float = THREADS_RECHECK_S, cores: int | None = None,
                 scope: Path | str | None = None):
        self.start_threads = torch.get_num_threads()
        self.cores = self.start_threads if cores is None else cores
        self.fixed, self.recheck_s, self._last, self.scope = threads > 0, recheck_s, -math.inf, scope
        self.threads = threads if self.fixed else self.cores
        torch.set_num_threads(self.threads)
        self.poll(force=True)

    def runs(self) -> int:
        """How many runs hold a run directory's lock now, this one included."""
        return len(run_holders(self.scope) | {os.getpid()})

    def poll(self, force: bool = False) -> int:
        """Re-count the runs (at most every ``recheck_s`` seconds unless ``force``); set and return the threads."""
        now = time.monotonic()
        if not self.fixed and (force or now - self._last >= self.recheck_s):
            self._last = now
            threads = max(1, self.cores // self.runs())
            if threads != self.threads:
                torch.set_num_threads(threads)
                self.threads = threads
        return self.threads

    def close(self) -> None:
        torch.set_num_threads(self.start_threads)


def capture_rng(generators: dict[str, torch.Generator | None] | None = None) -> dict:
    """Every RNG state as data: torch's global one, NumPy's, Python's, and each named generator."""
    name, keys, pos, has_gauss, cached = np.random.get_state()  # noqa: NPY002
    version, internal, gauss = random.getstate()
    state = {"torch": torch.get_rng_state(),
             "numpy": {"name": name, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                       "has_gauss": int(has_gauss), "cached": float(cached)},
             "python": {"version": int(version), "internal": torch.tensor(internal, dtype=torch.int64),
                        "gauss": gauss},
             "generators": {k: g.get_state() for k, g in (generators or {}).items() if g is not None}}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict, generators: dict[str, torch.Generator | None] | None = None) -> None:
    """Put back what :func:`capture_rng` captured (the named generators given here must match its names)."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],  # noqa: NPY002
                         n["cached"]))
    p = state["python"]
    random.setstate((p["version"], tuple(int(v) for v in p["internal"].tolist()), p["gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    saved = state["generators"]
    for key, gen in (generators or {}).items():
        if gen is None:
            continue
        if key not in saved:
            raise RunError(f"checkpoint holds no state for the generator {key!r} (it has {sorted(saved)})")
        gen.set_state(saved[key])


# ---------------------------------------------------------------------------------------------------
# Configs: what changed, and values of the wrong type
# ---------------------------------------------------------------------------------------------------
def config_diff(old: Any, new: Any, prefix: str = "") -> list[str]:
    """The dotted keys whose values differ between two JSON-like configs."""
    if isinstance(old, dict) and isinstance(new, dict):
        keys = sorted(set(old) | set(new))
        return [k for key in keys for k in config_diff(old.get(key, "<missing>"), new.get(key, "<missing>"),
                                                       f"{prefix}{key}.")]
    return [] if old == new else [prefix.rstrip(".")]


def _kind(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, (int, float)):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, (list, tuple)):
        return "list"
    if isinstance(value, dict):
        return "mapping"
    return type(value).__name__


def check_types(config: Any, defaults: Any, where: str, prefix: str = "") -> None:
    """Refuse (``RunError``) a key of ``config`` whose value has another kind than its default.

    A default of ``None`` accepts anything (it means "take it from elsewhere"); an int default accepts
    floats and the other way round only when the value is integral.
    """
    if isinstance(defaults, dict):
        if not isinstance(config, dict):
            raise RunError(f"{where}: {prefix.rstrip('.') or 'the config'} must be a mapping, "
                           f"got {json.dumps(config)}")
        for key, default in defaults.items():
            if key in config:
                check_types(config[key], default, where, f"{prefix}{key}.")
        return
    if defaults is None:
        return
    key = prefix.rstrip(".")
    got, want = _kind(config), _kind(defaults)
    ok = got == want or (want == "number" and got == "number")
    if want == "number" and isinstance(defaults, int) and not isinstance(defaults, bool) and got == "number":
        ok = float(config).is_integer()
    if not ok:
        raise RunError(f"{where}: key {key!r} holds {json.dumps(config)}, expected a {want} like "
                       f"{json.dumps(defaults)}")


# ---------------------------------------------------------------------------------------------------
# Schemas: what each file a trainer reads back may hold
# ---------------------------------------------------------------------------------------------------
def shown(value: Any) -> str:
    """``value`` as a message quotes it: JSON, a tensor by its dtype and shape, cut at 80 characters."""
    if isinstance(value, torch.Tensor):
        return f"a {str(value.dtype).replace('torch.', '')} tensor of shape {list(value.shape)}"
    try:
        text = json.dumps(json_ready(value), default=lambda v: f"<{type(v).__name__}>")
    except (TypeError, ValueError):
        text = f"<{type(value).__name__}>"
    return text if len(text) <= 80 else text[:77] + "..."


def _at(key: str, where: str) -> str:
    return f"{where}: key {key!r}" if key else where


class Spec:
    """What one value of a file may hold. :meth:`check` raises ``RunError`` naming the file (``where``), the
    dotted key and what was expected; ``expected`` says it in words ("an integer in [1, 100]")."""

    expected = "a value"

    def fits(self, value: Any) -> bool:
        return True

    def check(self, value: Any, key: str, where: str, partial: bool = False) -> None:
        if not self.fits(value):
            raise RunError(f"{_at(key, where)} holds {shown(value)}, expected {self.expected}")


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


class Int(Spec):
    """An integer (never a bool, never a float) in ``[lo, hi]``."""

    def __init__(self, lo: int | None = None, hi: int | None = None):
        self.lo, self.hi = lo, hi
        self.expected = ("an integer" + (f" in [{lo}, {hi}]" if lo is not None and hi is not None else
                                          f" >= {lo}" if lo is not None else f" <= {hi}" if hi is not None else ""))

    def fits(self, value):
        return (isinstance(value, int) and not isinstance(value, bool) and (self.lo is None or value >= self.lo)
                and (self.hi is None or value <= self.hi))


class Float(Spec):
    """A finite number (an integer is one too, a bool is not) between ``lo`` and ``hi``, each end open or closed."""

    def __init__(self, lo: float | None = None, hi: float | None = None, lo_open: bool = False,
                 hi_open: bool = False):
        self.lo, self.hi, self.lo_open, self.hi_open = lo, hi, lo_open, hi_open
        if lo is not None and hi is not None:
            span = f" in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
        elif lo is not None:
            span = f" {'>' if lo_open else '>='} {lo:g}"
        elif hi is not None:
            span = f" {'<' if hi_open else '<='} {hi:g}"
        else:
            span = ""
        self.expected = f"a finite number{span}"

    def fits(self, value):
        if not _number(value) or not math.isfinite(value):
            return False
        if self.lo is not None and (value <= self.lo if self.lo_open else value < self.lo):
            return False
        return self.hi is None or (value < self.hi if self.hi_open else value <= self.hi)


class Bool(Spec):
    expected = "true or false"

    def fits(self, value):
        return isinstance(value, bool)


class Str(Spec):
    """A string; ``pattern`` (a regex it must match in full) or ``check`` (raising ``ValueError``) narrow it."""

    def __init__(self, pattern: str | None = None, check: Callable[[str], Any] | None = None,
                 expected: str = "a string"):
        self.pattern, self.check_value, self.expected = pattern, check, expected

    def fits(self, value):
        return isinstance(value, str) and (self.pattern is None or re.fullmatch(self.pattern, value) is not None)

    def check(self, value, key, where, partial=False):
        super().check(value, key, where, partial)
        if self.check_value is not None:
            try:
                self.check_value(value)
            except ValueError as exc:
                raise RunError(f"{_at(key, where)} holds {shown(value)}: {exc}") from None


class OneOf(Spec):
    """One of ``values`` (of the same type: ``1`` is not ``True``)."""

    def __init__(self, *values):
        self.values = values
        self.expected = "one of " + ", ".join(json.dumps(v) for v in values)

    def fits(self, value):
        return any(value == v and type(value) is type(v) for v in self.values)


class Nullable(Spec):
    """``null`` or what ``spec`` allows."""

    def __init__(self, spec: Spec):
        self.spec, self.expected = spec, f"null or {spec.expected}"

    def check(self, value, key, where, partial=False):
        if value is not None:
            self.spec.check(value, key, where, partial)


class AnyOf(Spec):
    """What any one of ``specs`` allows (the first that fits is checked in depth)."""

    def __init__(self, *specs: Spec):
        self.specs, self.expected = specs, " or ".join(s.expected for s in specs)

    def check(self, value, key, where, partial=False):
        for spec in self.specs:
            try:
                return spec.check(value, key, where, partial)
            except RunError:
                continue
        raise RunError(f"{_at(key, where)} holds {shown(value)}, expected {self.expected}")


class ListOf(Spec):
    """A list (or tuple) of ``min_len`` to ``max_len`` items, each what ``item`` allows."""

    def __init__(self, item: Spec, min_len: int = 0, max_len: int | None = None):
        self.item, self.min_len, self.max_len = item, min_len, max_len
        size = (f"{min_len}" if max_len == min_len else f"{min_len} or more" if max_len is None
                else f"{min_len} to {max_len}")
        self.expected = f"a list of {size} items, each {item.expected}"

    def check(self, value, key, where, partial=False):
        if not isinstance(value, (list, tuple)) or len(value) < self.min_len or (
                self.max_len is not None and len(value) > self.max_len):
            raise RunError(f"{_at(key, where)} holds {shown(value)}, expected {self.expected}")
        for i, item in enumerate(value):
            self.item.check(item, f"{key}[{i}]", where, partial)


class MapOf(Spec):
    """A mapping of any keys (each matching ``keys``, a regex, if given) to what ``value`` allows."""

    def __init__(self, value: Spec, keys: str | None = None, key_type: type = str):
        self.value, self.keys, self.key_type = value, keys, key_type
        self.expected = f"a mapping of {key_type.__name__} keys to {value.expected}"

    def check(self, value, key, where, partial=False):
        if not isinstance(value, dict):
            raise RunError(f"{_at(key, where)} holds {shown(value)}, expected {self.expected}")
        for k, v in value.items():
            if not isinstance(k, self.key_type) or isinstance(k, bool) or (
                    self.keys is not None and re.fullmatch(self.keys, str(k)) is None):
                raise RunError(f"{_at(key, where)} has the key {shown(k)}, expected {self.expected}")
            self.value.check(v, f"{key}.{k}" if key else str(k), where, partial)


class Record(Spec):
    """A mapping with these keys (``fields``: key -> spec), all required but ``optional`` ones, and no others.

    ``name`` says what the mapping is ("a qtable run's config"): a file with keys missing and keys of its own
    is reported as not one. ``hint(key)`` may say where an unknown key belongs. ``extra`` lets other keys be
    (what a reader does not use). ``partial`` (a ``--config`` file, which overrides some keys) lets keys be
    missing at every level.
    """

    def __init__(self, fields: dict[str, Spec], optional: tuple[str, ...] = (), name: str | None = None,
                 hint: Callable[[str], str] | None = None, extra: bool = False):
        self.fields, self.optional, self.name, self.hint, self.extra = fields, optional, name, hint, extra
        self.expected = name or "a mapping"

    def check(self, value, key, where, partial=False):
        if not isinstance(value, dict):
            raise RunError(f"{_at(key, where)} holds {shown(value)}, expected {self.expected}")
        dotted = (lambda k: f"{key}.{k}") if key else str
        missing = [] if partial else [k for k in self.fields if k not in value and k not in self.optional]
        unknown = [] if self.extra else [k for k in value if k not in self.fields]
        if missing and unknown and self.name:
            raise RunError(f"{where}: not {self.name} (key {dotted(missing[0])!r} is missing"
                           f"{f' and {len(missing) - 1} more' if len(missing) > 1 else ''}, and it holds "
                           f"{dotted(unknown[0])!r}, which {self.name} has not)")
        if missing:
            k = missing[0]
            raise RunError(f"{where}: key {dotted(k)!r} is missing, expected {self.fields[k].expected}")
        if unknown:
            k = unknown[0]
            hint = self.hint(k) if self.hint is not None else ""
            raise RunError(f"{where}: unknown key {dotted(str(k))!r}{f' ({hint})' if hint else ''}")
        for k, spec in self.fields.items():
            if k in value:
                spec.check(value[k], dotted(k), where, partial)


class Tensor(Spec):
    """A tensor of ``dtype`` (one or a tuple) and ``shape`` (sizes, ``None`` for any size)."""

    def __init__(self, dtype: torch.dtype | tuple[torch.dtype, ...] | None = None,
                 shape: tuple[int | None, ...] | None = None):
        self.dtypes = dtype if isinstance(dtype, tuple) or dtype is None else (dtype,)
        self.shape = shape
        kind = "/".join(str(d).replace("torch.", "") for d in self.dtypes) + " " if self.dtypes else ""
        size = "" if shape is None else f" of shape [{', '.join('*' if n is None else str(n) for n in shape)}]"
        self.expected = f"a {kind}tensor{size}"

    def fits(self, value):
        if not isinstance(value, torch.Tensor) or (self.dtypes and value.dtype not in self.dtypes):
            return False
        return self.shape is None or (value.dim() == len(self.shape) and all(
            n is None or n == m for n, m in zip(self.shape, value.shape)))


class Anything(Spec):
    expected = "any value"


def validate(value: Any, spec: Spec, where: str, partial: bool = False) -> Any:
    """``value`` if it fits ``spec``; else ``RunError`` naming ``where`` (the file), the key and what was expected."""
    spec.check(value, "", where, partial)
    return value


def rng_spec(generators: tuple[str, ...] = (), optional: tuple[str, ...] = ()) -> Record:
    """What :func:`capture_rng` saves, with the named generators (those in ``optional`` may be absent)."""
    state = Tensor(torch.uint8, (None,))
    return Record({
        "torch": state,
        "numpy": Record({"name": OneOf("MT19937"), "keys": Tensor(torch.int64, (624,)), "pos": Int(0, 624),
                         "has_gauss": Int(0, 1), "cached": Float()}),
        "python": Record({"version": Int(), "internal": Tensor(torch.int64, (625,)), "gauss": Nullable(Float())}),
        "generators": Record(dict.fromkeys(generators, state), optional=optional) if generators else MapOf(state),
        "cuda": ListOf(state)}, optional=("cuda",), name="an RNG state")


# ---------------------------------------------------------------------------------------------------
# The run directory
# ---------------------------------------------------------------------------------------------------
class RunDir:
    """One run's directory (see the module docstring)."""

    def __init__(self, path: Path | str):
        self.path = Path(path)
        self._latest_broken = False  # set when a load fell back to the previous checkpoint

    def __repr__(self) -> str:
        return f"RunDir({str(self.path)!r})"

    def file(self, name: str) -> Path:
        return self.path / name

    # -- starting and resuming
    @classmethod
    def start(cls, path: Path | str, config: dict, overwrite: bool = False) -> RunDir:
        """A fresh run in ``path``: refuses a directory holding files (its lock file aside) unless ``overwrite``;
        writes ``config.json``. The caller holds the directory's :class:`RunLock` from before this call."""
        run = cls(path)
        if run.path.exists() and not run.path.is_dir():
            raise RunError(f"{run.path}: is a file, expected a run directory")
        if run.path.is_dir() and holds_files(run.path):
            if not overwrite:
                what = "a run" if run.file(CONFIG).exists() else "other files"
                raise RunError(f"{run.path}: already holds {what}; pass --resume {run.path} to continue it or "
                               "--overwrite to replace it")
            for name in (CONFIG, METRICS, CHECKPOINT, PREVIOUS):
                if run.file(name).exists():
                    run.file(name).unlink()
        run.path.mkdir(parents=True, exist_ok=True)
        run.write_json(CONFIG, config)
        return run

    @classmethod
    def saved(cls, path: Path | str, schema: Spec | dict | None = None) -> tuple[RunDir, dict]:
        """The run in ``path`` and its saved config, checked against ``schema`` (a :class:`Spec`; a dict of
        defaults is the older, type-only check :func:`check_types`), and that it holds a checkpoint. Reads only."""
        run = cls(path)
        if not run.path.is_dir():
            raise RunError(f"{run.path}: no such run directory")
        config = run.read_json(CONFIG)
        if not isinstance(config, dict):
            raise RunError(f"{run.file(CONFIG)}: must hold a mapping, got {type(config).__name__}")
        if isinstance(schema, Spec):
            validate(config, schema, str(run.file(CONFIG)))
        elif schema is not None:
            check_types(config, schema, str(run.file(CONFIG)))
        if not run.has_checkpoint():
            raise RunError(f"{run.path}: holds no checkpoint ({CHECKPOINT}) to resume from")
        return run, config

    @classmethod
    def resume(cls, path: Path | str, schema: Spec | dict | None = None) -> tuple[RunDir, dict]:
        """:meth:`saved`, and that this process can write the directory (:func:`check_writable`): a resumed run
        must, and finding out at its first checkpoint would waste the training before it."""
        run, config = cls.saved(path, schema)
        check_writable(run.path)
        return run, config

    # -- files
    def write_json(self, name: str, obj: Any) -> None:
        write_json(self.file(name), obj)

    def read_json(self, name: str, schema: Spec | None = None) -> Any:
        """The JSON in ``name``; checked against ``schema`` if given."""
        data = read_json(self.file(name))
        return data if schema is None else validate(data, schema, str(self.file(name)))

    def save_tensors(self, name: str, obj: Any) -> None:
        save_tensors(self.file(name), obj)

    def load_tensors(self, name: str, map_location=None) -> Any:
        return load_tensors(self.file(name), map_location)

    def finished(self, schema: Spec | None = None) -> bool:
        """Whether the run wrote its ``metrics.json`` (its last file) and the file is intact (and fits ``schema``)."""
        try:
            self.read_json(METRICS, schema)
        except RunError:
            return False
        return True

    # -- checkpoints
    def has_checkpoint(self) -> bool:
        return self.file(CHECKPOINT).is_file() or self.file(PREVIOUS).is_file()

    def save_checkpoint(self, state: dict) -> None:
        """Save ``state`` (data only) with the run's config inside; the previous checkpoint becomes the fallback.

        The new file is written in full first; only then does the latest become the previous one and the new
        one the latest (two renames), so an interrupted save leaves both checkpoints as they were."""
        state = {**state, "config": self.read_json(CONFIG)}

        def rotate():
            if self._latest_broken:  # the broken latest file must not replace the intact fallback
                self.file(CHECKPOINT).unlink(missing_ok=True)
                self._latest_broken = False
            elif self.file(CHECKPOINT).is_file():
                os.replace(self.file(CHECKPOINT), self.file(PREVIOUS))

        replace_from_temp(self.file(CHECKPOINT), lambda tmp: torch.save(state, tmp), rotate)

    def _checked(self, name: str, map_location, schema: Spec | None, check: Callable[[dict], Any] | None) -> dict:
        """The checkpoint in ``name`` if it loads as data and is one of this run: a mapping with its config
        inside, the rest fitting ``schema``, and ``check(state)`` passing; else ``RunError`` naming the file."""
        path = self.file(name)
        state = self.load_tensors(name, map_location)
        if not isinstance(state, dict) or not isinstance(state.get("config"), dict):
            raise RunError(f"{path}: not a checkpoint of this project (no config inside; it holds {shown(state)})")
        if schema is not None:
            validate({k: v for k, v in state.items() if k != "config"}, schema, str(path))
        if check is not None:
            try:
                check(state)
            except RunError as exc:
                raise RunError(f"{path}: not a checkpoint of this run ({exc})") from None
            except (ValueError, TypeError, KeyError, IndexError, RuntimeError, AttributeError) as exc:
                text = " ".join(str(exc).split())[:200]
                raise RunError(f"{path}: not a checkpoint of this run ({type(exc).__name__}: {text})") from None
        return state

    def load_checkpoint(self, map_location=None, mutable: tuple[str, ...] = (), schema: Spec | None = None,
                        check: Callable[[dict], Any] | None = None) -> dict:
        """The latest valid checkpoint, falling back to the previous one (with a warning) when the latest is
        missing, damaged or loads but is no checkpoint of this run (not fitting ``schema``, or failing
        ``check(state)``, which raises for a state this run cannot use); refuses one whose config differs from
        ``config.json`` (naming the key), except in the dotted keys listed in ``mutable`` (settings a resume may
        change, such as a longer run)."""
        try:
            state = self._checked(CHECKPOINT, map_location, schema, check)
        except RunError as latest:
            if not self.file(PREVIOUS).is_file():
                raise
            try:
                state = self._checked(PREVIOUS, map_location, schema, check)
            except RunError as previous:
                raise RunError(f"{latest}; and the previous checkpoint is unusable too: {previous}") from None
            self._latest_broken = True
            print(f"warning: {latest}; resuming from the previous checkpoint {self.file(PREVIOUS)}", file=sys.stderr)
        changed = [k for k in config_diff(state["config"], self.read_json(CONFIG)) if k not in mutable]
        if changed:
            raise RunError(f"{self.file(CONFIG)}: edited since the checkpoint was written (key {changed[0]!r}"
                           f"{f' and {len(changed) - 1} more' if len(changed) > 1 else ''}); resuming would change "
                           "the experiment: restore it, or start a new run")
        return state
