"""Tests of trainers.reproduce: one tiny end-to-end reproduction (every stage, the report, the figures), its
reuse on a second call, continuation after an interrupted stage, bad input, and the statistics it uses."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from trainers import reproduce

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
VERDICTS = ("supported", "not supported", "inconclusive", "not tested")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce") / "results"
    report = reproduce.main(["--scale", "tiny", "--out", str(out), "--quiet"])
    return out, report


def _stage_markers(out: Path) -> dict:
    return {s: json.loads((out / s / "STAGE.json").read_text()) for s in reproduce.STAGES}


def test_report_holds_every_table_with_numbers(tiny):
    out, report = tiny
    assert report == out / "REPORT.md"
    text = report.read_text()
    assert "tiny" in text and "NOT the paper-scale" in text
    for heading in ("Table 1", "Table 2", "Q-learning success against noise", "NEAT", "DQN",
                    "conclusions, checked", "Machine, versions"):
        assert heading in text, heading
    # the paper's numbers sit beside ours
    for paper_value in ("66.98%", "32.85%", "0.016", "0.69"):
        assert paper_value in text
    table1 = text.split("### Table 1")[1].split("### Table 2")[0]
    for arm in ("no filter", "Kalman filter", "particle filter"):
        row = next(line for line in table1.splitlines() if line.startswith(f"| {arm} |"))
        cells = [c.strip() for c in row.strip("|").split("|")][1:]
        assert len(cells) == 8 and all(re.match(r"-?\d", c) for c in cells), row
    table2 = text.split("### Table 2")[1].split("###")[0]
    assert len(re.findall(r"\| (no filter|Kalman filter|particle filter) \| \d+\.\d%", table2)) == 3
    # two seeds in the Q-learning stage: intervals over seeds, not n=1
    assert "[" in table1 and "(n=1)" not in table1
    # versions and the machine
    for name in ("python", "torch", "torchrl", "tensordict", "neat-python"):
        assert name in text.split("Machine, versions")[1]


def test_claim_verdicts_are_computed(tiny):
    out, _ = tiny
    data = json.loads((out / "reproduce.json").read_text())
    claims = data["claims"]
    assert len(claims) >= 8
    assert all(c["verdict"].startswith(VERDICTS) for c in claims)
    assert any(c["claim"].startswith("Q-learning: filtering raises the success rate") for c in claims)
    assert any("robust at elevated noise" in c["claim"] for c in claims)
    # each evidence carries numbers
    measured = [c for c in claims if not c["verdict"].startswith("not tested") and not c["claim"].startswith("Both")]
    assert all(re.search(r"\d", c["evidence"]) for c in measured)


def test_figures_exist_and_are_pngs(tiny):
    out, report = tiny
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report.read_text())
    for must in ("qtable/learning_curves.png", "qtable/late_phase.png", "qtable/paths.png", "sweep/sweep.png",
                 "neat/retest.png", "dqn/compare.png"):
        assert must in links
    assert any(link.startswith("neat/fitness-") for link in links)
    for link in links:
        data = (out / link).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 1000, link


def test_second_call_reuses_every_stage(tiny, capsys):
    out, _ = tiny
    before = _stage_markers(out)
    metrics = out / "qtable" / "none-s0" / "metrics.json"
    mtime = metrics.stat().st_mtime_ns
    capsys.readouterr()
    reproduce.main(["--scale", "tiny", "--out", str(out), "--quiet"])
    printed = capsys.readouterr().out
    for stage in reproduce.STAGES:
        assert f"stage {stage}: reused" in printed
    assert _stage_markers(out) == before
    assert metrics.stat().st_mtime_ns == mtime
    assert "| reused |" in (out / "REPORT.md").read_text()


def test_interrupted_stage_continues_with_its_finished_units(tiny, capsys):
    out, _ = tiny
    dqn = out / "dqn"
    kept = (dqn / "none-seed0" / "UNIT.json").read_text()
    (dqn / "STAGE.json").unlink()  # as if the process died inside the dqn stage ...
    (dqn / "pf-seed0" / "UNIT.json").unlink()  # ... before its pf run was marked done
    capsys.readouterr()
    reproduce.main(["--scale", "tiny", "--out", str(out), "--quiet", "--stages", "dqn"])
    printed = capsys.readouterr().out
    assert "unit dqn none seed 0: reused" in printed and "unit dqn pf seed 0: start" in printed
    assert (dqn / "none-seed0" / "UNIT.json").read_text() == kept
    assert (dqn / "STAGE.json").is_file() and (dqn / "pf-seed0" / "UNIT.json").is_file()


@pytest.mark.parametrize("argv, words", [
    (["--seeds", "0"], "--seeds"),
    (["--seeds", "two"], "--seeds"),
    (["--quick", "--scale", "paper"], "--quick"),
])
def test_bad_flags_exit_with_one_line(argv, words):
    with pytest.raises(SystemExit) as exc:
        reproduce.main(argv)
    message = str(exc.value.code)
    assert words in message and "\n" not in message


def test_unwritable_out_exits_with_one_line(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    with pytest.raises(SystemExit) as exc:
        reproduce.main(["--scale", "tiny", "--out", str(blocker / "results")])
    assert "cannot write to --out" in str(exc.value.code)


def test_cli_bad_input_prints_no_traceback():
    proc = subprocess.run([sys.executable, "-m", "trainers.reproduce", "--seeds", "0"], capture_output=True,
                          text=True, cwd=Path(reproduce.__file__).resolve().parents[1])
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("df, expected", [(1, 12.7062), (2, 4.3027), (4, 2.7764), (30, 2.0423)])
def test_t_quantile_matches_the_table(df, expected):
    assert reproduce.t_quantile(0.975, df) == pytest.approx(expected, abs=2e-3)


def test_mean_ci_and_verdict():
    one = reproduce.mean_ci([0.5])
    assert one["n"] == 1 and one["lo"] is None
    s = reproduce.mean_ci([1.0, 2.0, 3.0])
    assert s["mean"] == pytest.approx(2.0)
    assert s["hi"] - s["mean"] == pytest.approx(reproduce.t_quantile(0.975, 2) / math.sqrt(3))
    assert reproduce.mean_ci([0.9, 1.0], bounds=(0.0, 1.0))["hi"] == 1.0
    high, low = reproduce.mean_ci([10.0, 10.1, 9.9]), reproduce.mean_ci([1.0, 1.1, 0.9])
    assert reproduce.verdict(high, low) == "supported"
    assert reproduce.verdict(low, high) == "not supported"
    assert reproduce.verdict(low, high, higher_is_better=False) == "supported"
    assert reproduce.verdict(high, high).startswith("inconclusive")
    assert reproduce.verdict(one, high).startswith("inconclusive")
