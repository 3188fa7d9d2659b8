"""The experiment runner: skip finished units, retry once, report failures, survive a killed worker (Ray)."""

import os
import sys
from pathlib import Path

import pytest

from trainers.experiments import Unit, run_units

HERE = str(Path(__file__).resolve().parent)


def units(tmp_path, modes):
    return [Unit(f"u{i}-{m}", "flaky_trainer", ["--mode", m, "--value", str(i)], tmp_path / f"u{i}")
            for i, m in enumerate(modes)]


@pytest.fixture
def importable(monkeypatch):
    monkeypatch.syspath_prepend(HERE)
    monkeypatch.setenv("PYTHONPATH", HERE + (":" + sys.path[0] if sys.path else ""))


def test_local_runner_retries_reports_and_skips(tmp_path, importable):
    us = units(tmp_path, ["ok", "raise-once", "raise"])
    res = run_units(us, workers=0, progress=False)
    assert res["u0-ok"]["status"] == "done"
    assert res["u0-ok"]["metrics"] == {"value": 0.0, "tries": 1, "niceness": os.nice(0)}
    assert res["u1-raise-once"]["status"] == "done" and res["u1-raise-once"]["metrics"]["tries"] == 2
    assert res["u2-raise"]["status"] == "failed" and "planned failure on try 2" in res["u2-raise"]["error"]
    assert (tmp_path / "u2" / "tries.txt").read_text() == "2"  # one try and exactly one retry
    again = run_units(us[:2], workers=0, progress=False)
    assert {r["status"] for r in again.values()} == {"reused"}
    assert (tmp_path / "u0" / "tries.txt").read_text() == "1"  # not run again
    assert "$ python -m flaky_trainer" in (tmp_path / "u0" / "unit.log").read_text()


def test_duplicate_names_are_refused(tmp_path):
    u = Unit("same", "qtable", [], tmp_path / "a")
    with pytest.raises(ValueError, match="duplicates"):
        run_units([u, Unit("same", "qtable", [], tmp_path / "b")], progress=False)
    with pytest.raises(ValueError, match="trainer must be"):
        Unit("x", "not a-module", [], tmp_path)


@pytest.mark.slow
def test_ray_runner_survives_a_killed_worker(tmp_path, importable):
    pytest.importorskip("ray")
    us = units(tmp_path, ["ok", "die-once", "raise", "ok"])
    res = run_units(us, workers=2, progress=False)
    assert res["u0-ok"]["status"] == "done" and res["u3-ok"]["status"] == "done"
    assert res["u0-ok"]["metrics"]["niceness"] == os.nice(0)  # the units keep this process's priority
    assert res["u1-die-once"]["status"] == "done" and res["u1-die-once"]["metrics"]["tries"] == 2
    assert res["u2-raise"]["status"] == "failed" and "planned failure" in res["u2-raise"]["error"]
    assert (tmp_path / "u2" / "tries.txt").read_text() == "2"
