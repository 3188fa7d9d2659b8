"""The trainers' one-line command-line errors, as the tests expect them, and a run directory held by another
process (its lock), as a second writer finds it."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LOCK_NAME = ".torchpf-run.lock"  # trainers.rundir.LOCK, spelled out so the bare holder needs no import


def expect_one_line_exit(capsys, main, prog: str, argv) -> str:
    """Run ``main(argv)``, expect exit code 2 and exactly one stderr line ``<prog>: error: ...``; return it."""
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), lines
    return lines[0]


_REAL = ("import sys; from trainers.rundir import RunLock; RunLock(sys.argv[1]).acquire(); "
         "print('held', flush=True); sys.stdin.read()")
_BARE = ("import fcntl, os, sys; os.makedirs(sys.argv[1], exist_ok=True); "
         f"f = open(os.path.join(sys.argv[1], {LOCK_NAME!r}), 'w'); fcntl.flock(f, fcntl.LOCK_EX); "
         "print('held', flush=True); sys.stdin.read()")


@contextlib.contextmanager
def lock_held_elsewhere(directory, real: bool = True):
    """Another process (a real one, not a thread) holding the lock of the run directory ``directory`` until the
    block ends: ``trainers.rundir.RunLock`` itself (``real``), or a bare ``flock`` on its lock file (starts in
    milliseconds: no torch to import). Yields the process."""
    child = subprocess.Popen([sys.executable, "-c", _REAL if real else _BARE, str(directory)], cwd=ROOT,
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                             env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        assert child.stdout.readline().strip() == "held"
        yield child
    finally:
        child.kill()
        child.wait()


def snapshot(directory) -> dict[str, bytes]:
    """Every file under ``directory`` (but a run lock another process holds there) by relative path, with its
    bytes: what "nothing is written" compares."""
    root = Path(directory)
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != LOCK_NAME}


def dead_pid() -> int:
    """The pid of a process that has ended (a writer killed before it could clean up)."""
    return int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True, check=True).stdout)


def deny_writes(monkeypatch, directory: Path) -> None:
    """``os.access`` says ``directory`` may not be written, as for a user without the right (root writes anywhere)."""
    real_access = os.access

    def read_only(path, mode, **kw):
        return False if mode & os.W_OK and Path(path) == Path(directory) else real_access(path, mode, **kw)

    monkeypatch.setattr(os, "access", read_only)
