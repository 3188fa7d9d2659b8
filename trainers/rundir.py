"""A run directory: its config, atomic writes, checkpoints as data, and every RNG captured for exact resume.

A run directory holds ``config.json`` (written when the run starts), the files the trainer writes
(``metrics.json`` last: its presence marks a finished run) and ``checkpoint.pt`` with the previous
checkpoint kept beside it as ``checkpoint.prev.pt``. Every write goes to a temporary file first and is
moved into place with ``os.replace``, so an interrupted write never leaves a half-written file.

Checkpoints are data: nested dicts and lists of tensors, numbers, strings, booleans and ``None``,
saved with ``torch.save`` and loaded with ``torch.load(weights_only=True)``, which refuses anything
that would run code when loaded. A checkpoint records the config it was written under; resuming a
run whose ``config.json`` was edited since is refused, naming the key.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import pickle
import random
import sys
import tempfile
import time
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


class RunError(ValueError):
    """A run directory or one of its files is unusable; the message is one line naming the file."""


# ---------------------------------------------------------------------------------------------------
# Atomic files
# ---------------------------------------------------------------------------------------------------
def _replace_from_temp(path: Path, write) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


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
    if it is missing, empty, truncated, not a torch file, or holds anything but data."""
    path = Path(path)
    if not path.is_file():
        raise RunError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise RunError(f"{path}: the file is empty")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else "not data"
        raise RunError(f"{path}: refused, it holds more than tensors and plain values ({first})") from None
    except Exception as exc:  # garbage bytes fail inside the unpickler in many ways (IndexError, struct.error...)
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise RunError(f"{path}: not a readable checkpoint (truncated or corrupt: {first})") from None


# ---------------------------------------------------------------------------------------------------
# Seeding, threads and RNG state
# ---------------------------------------------------------------------------------------------------
def seed_everything(seed: int) -> None:
    """Seed torch's, NumPy's and Python's global generators."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002
    random.seed(seed)


THREADS_RECHECK_S = 0.5  # how often a run with the default thread rule re-counts the runs sharing the machine


class CoreShare:
    """The default thread rule (``threads: 0``): a run uses its even share of the cores, re-counted as runs come and go.

    While it runs, every run of the trainers holds an exclusive lock (``fcntl.flock``) on a file of its own in
    ``directory`` (default ``torchpf-runs-<user id>`` in the temp dir); the system drops a lock when its process
    ends, however it ends. :meth:`poll` counts the locks held and sets ``max(1, cores // runs)`` threads, where
    ``cores`` defaults to torch's own thread count at the start (the cores the process may use, or
    ``OMP_NUM_THREADS``): a run alone keeps torch's default, runs started together split the cores instead of
    each spinning ``cores`` threads on them. ``threads > 0`` sets that many threads and keeps them (the run
    still counts for the others). Without ``fcntl`` (Windows), or when ``directory`` cannot be written, a run
    counts only itself. :meth:`close` releases the lock and restores the thread count found at the start. The
    thread count does not change a run's results.
    """

    def __init__(self, threads: int = 0, directory: str | Path | None = None, recheck_s: float = THREADS_RECHECK_S,
                 cores: int | None = None):
        self.start_threads = torch.get_num_threads()
        self.cores = self.start_threads if cores is None else cores
        self.fixed, self.recheck_s, self._last = threads > 0, recheck_s, -math.inf
        user = os.getuid() if hasattr(os, "getuid") else "user"
        self.directory = Path(tempfile.gettempdir()) / f"torchpf-runs-{user}" if directory is None else Path(directory)
        self._lock = self._acquire()
        self.threads = threads if self.fixed else self.cores
        torch.set_num_threads(self.threads)
        self.poll(force=True)

    def _acquire(self):
        """An open file of ``directory`` whose lock this process holds (``None`` without ``fcntl`` or when the
        directory cannot be written: the run then counts only itself)."""
        if fcntl is None:
            return None
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            for i in itertools.count():
                f = open(self.directory / f"run-{i}.lock", "a")  # held open until close()
                try:
                    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    return f
                except BlockingIOError:
                    f.close()
        except OSError:
            return None

    def runs(self) -> int:
        """How many runs hold a lock in ``directory`` now, this one included."""
        if self._lock is None:
            return 1
        held = 1
        for path in self.directory.glob("run-*.lock"):
            if path.name != Path(self._lock.name).name:
                try:
                    with open(path, "a") as f:
                        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                        fcntl.flock(f, fcntl.LOCK_UN)
                except BlockingIOError:
                    held += 1
                except OSError:  # gone or unreadable: not a run
                    pass
        return held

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
        if self._lock is not None:
            self._lock.close()
            self._lock = None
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
        """A fresh run in ``path``: refuses a non-empty directory unless ``overwrite``; writes ``config.json``."""
        run = cls(path)
        if run.path.exists() and not run.path.is_dir():
            raise RunError(f"{run.path}: is a file, expected a run directory")
        if run.path.is_dir() and any(run.path.iterdir()):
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
    def resume(cls, path: Path | str, defaults: dict | None = None) -> tuple[RunDir, dict]:
        """The run in ``path`` and its saved config, type-checked against ``defaults``."""
        run = cls(path)
        if not run.path.is_dir():
            raise RunError(f"{run.path}: no such run directory")
        config = run.read_json(CONFIG)
        if not isinstance(config, dict):
            raise RunError(f"{run.file(CONFIG)}: must hold a mapping, got {type(config).__name__}")
        if defaults is not None:
            check_types(config, defaults, str(run.file(CONFIG)))
        if not run.has_checkpoint():
            raise RunError(f"{run.path}: holds no checkpoint ({CHECKPOINT}) to resume from")
        return run, config

    # -- files
    def write_json(self, name: str, obj: Any) -> None:
        write_json(self.file(name), obj)

    def read_json(self, name: str) -> Any:
        return read_json(self.file(name))

    def save_tensors(self, name: str, obj: Any) -> None:
        save_tensors(self.file(name), obj)

    def load_tensors(self, name: str, map_location=None) -> Any:
        return load_tensors(self.file(name), map_location)

    def finished(self) -> bool:
        """Whether the run wrote its ``metrics.json`` (its last file) and the file is intact."""
        try:
            self.read_json(METRICS)
        except RunError:
            return False
        return True

    # -- checkpoints
    def has_checkpoint(self) -> bool:
        return self.file(CHECKPOINT).is_file() or self.file(PREVIOUS).is_file()

    def save_checkpoint(self, state: dict) -> None:
        """Save ``state`` (data only) with the run's config inside; the previous checkpoint becomes the fallback."""
        state = {**state, "config": self.read_json(CONFIG)}
        if self._latest_broken:  # the broken latest file must not replace the intact fallback
            self.file(CHECKPOINT).unlink(missing_ok=True)
            self._latest_broken = False
        elif self.file(CHECKPOINT).is_file():
            os.replace(self.file(CHECKPOINT), self.file(PREVIOUS))
        self.save_tensors(CHECKPOINT, state)

    def load_checkpoint(self, map_location=None, mutable: tuple[str, ...] = ()) -> dict:
        """The latest intact checkpoint (falling back to the previous one, with a warning); refuses one whose
        config differs from ``config.json`` (naming the key), except in the dotted keys listed in ``mutable``
        (settings a resume may change, such as a longer run)."""
        try:
            state = self.load_tensors(CHECKPOINT, map_location)
        except RunError as latest:
            if not self.file(PREVIOUS).is_file():
                raise
            state = self.load_tensors(PREVIOUS, map_location)
            self._latest_broken = True
            print(f"warning: {latest}; resuming from the previous checkpoint {self.file(PREVIOUS)}", file=sys.stderr)
        if not isinstance(state, dict) or "config" not in state:
            raise RunError(f"{self.file(CHECKPOINT)}: not a checkpoint of this project (no config inside)")
        changed = [k for k in config_diff(state["config"], self.read_json(CONFIG)) if k not in mutable]
        if changed:
            raise RunError(f"{self.file(CONFIG)}: edited since the checkpoint was written (key {changed[0]!r}"
                           f"{f' and {len(changed) - 1} more' if len(changed) > 1 else ''}); resuming would change "
                           "the experiment: restore it, or start a new run")
        return state
