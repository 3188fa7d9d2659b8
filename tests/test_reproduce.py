"""Tests of trainers.reproduce: one tiny end-to-end reproduction (every stage, the report, the figures), its
reuse on a second call, an interrupted unit resumed, a report over stages run separately, and bad input."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from trainers import reproduce

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
VERDICTS = {"supported", "contradicted", "inconclusive", "not tested", "runs", "equivalent", "not shown equivalent",
            "not decidable"}
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce") / "results"
    report = reproduce.main(["--scale", "tiny", "--out", str(out), "--quiet", "--workers", "2"])  # local Ray
    return out, report


def units(out: Path) -> dict:
    return {u["name"]: u for u in json.loads((out / "units.json").read_text())["units"]}


def test_every_unit_ran_and_is_recorded(tiny):
    out, _ = tiny
    recorded = units(out)
    stages = {u["meta"]["stage"] for u in recorded.values()}
    assert stages == {"qtable", "sweep", "neat", "dqn"}
    qtable = [u for u in recorded.values() if u["meta"]["stage"] == "qtable"]
    assert sorted((u["meta"]["filter"], u["meta"]["seed"]) for u in qtable) == [
        (f, s) for f in ("kf", "none", "pf") for s in (0, 1)]
    for u in recorded.values():
        assert u["status"] in ("done", "failed")
        if u["status"] == "done":
            runs = [out / u["out"]] if u["seeds"] is None else [out / u["out"] / f"seed-{k}" for k in u["seeds"]]
            assert all((run / "metrics.json").is_file() for run in runs)
    neat = [u for u in recorded.values() if u["meta"]["stage"] == "neat"]  # every arm's seeds side by side
    assert sorted((u["meta"]["car"], u["meta"]["filter"], tuple(u["seeds"])) for u in neat) == [
        (car, f, (0,)) for car in ("actuation", "deterministic") for f in ("dead-reckoning", "none", "pf", "pose")]
    assert {(u["meta"]["level"], u["meta"]["track"]) for u in neat} == {("20/50", "default")}
    assert all(u["status"] == "done" for u in recorded.values() if u["meta"]["stage"] in ("qtable", "sweep"))


def test_report_holds_every_table_with_numbers(tiny):
    out, report = tiny
    assert report == out / "REPORT.md"
    text = report.read_text()
    assert "`tiny` run" in text and "NOT the paper-scale" in text
    for heading in ("Headline", "Table 1", "Table 2", "success against noise", "NEAT", "DQN", "conclusions, checked",
                    "Machine, versions"):
        assert heading in text, heading
    for paper_value in ("66.98%", "32.85%", "0.016", "0.69"):
        assert paper_value in text
    table1 = text.split("### Table 1")[1].split("### Table 2")[0]
    for arm in ("no filter", "Kalman filter", "particle filter"):
        row = next(line for line in table1.splitlines() if line.startswith(f"| {arm} |"))
        cells = [c.strip() for c in row.strip("|").split("|")][1:]
        assert cells[0] == "2" and len(cells) == 9 and all(re.match(r"-?\d", c) for c in cells), row
        assert "(n=1)" not in row  # two seeds: intervals over seeds
    table2 = text.split("### Table 2")[1].split("##")[0]
    assert len(re.findall(r"\| (no filter|Kalman filter|particle filter) \| \d+\.\d%", table2)) == 3
    for name in ("python", "torch", "torchrl", "tensordict", "neat-python", "scipy"):
        assert name in text.split("Machine, versions")[1]
    assert re.search(r"ran its units on a local Ray with 2 workers in \d+ s of wall time", text)
    assert "| neat | 8 | 8 | 8 | 0 | 0 |" in text  # 2 car settings x 4 arms, one seed each


def test_claims_carry_their_data_and_verdicts(tiny):
    out, _ = tiny
    data = json.loads((out / "report.json").read_text())
    claims = {c["id"]: c for c in data["claims"]}
    assert {"qtable.success", "qtable.late_cv", "qtable.early_cv", "dqn.plugs_in", "neat.paths"} <= set(claims)
    assert all(c["verdict"] in VERDICTS for c in claims.values())
    success = claims["qtable.success"]
    assert (success["a"]["arm"], success["b"]["arm"], success["a"]["n"]) == ("pf", "none", 2)
    assert success["difference"]["paired"] and success["difference"]["diff"] == pytest.approx(
        success["a"]["mean"] - success["b"]["mean"])
    assert claims["qtable.late_cv"]["higher_is_better"] is False
    assert claims["qtable.early_cv"]["a"]["arm"] == "none"  # the paper's text: the unfiltered CV is the higher
    # the verdict table gives each claim's effect size and how many runs each arm had
    row = next(line for line in (out / "REPORT.md").read_text().splitlines()
               if line.startswith("| Q-learning: filtering raises the success rate"))
    d = success["difference"]["effect_size"]
    assert f"effect size (Cohen's d of the paired differences) {reproduce.report.number(d)}; n = 2 and 2 seeds" in row
    # NEAT: each filter against no filter and the pose filter against dead reckoning, on each car, measured by
    # the winners' re-test at the training noise of the per-seed runs of the units
    for car, suffix in (("deterministic", ""), ("actuation", "-actuation")):
        for arm, control in (("pf", "none"), ("pose", "none"), ("pose", "dead-reckoning")):
            retest = claims[f"neat.retest.{arm}-vs-{control}@{car}/20/50"]
            assert (retest["a"]["arm"], retest["b"]["arm"], retest["a"]["n"], retest["b"]["n"]) == (arm, control, 1, 1)
            seed0 = json.loads((out / "neat" / f"{arm}-a20-d50{suffix}" / "seed-0" / "metrics.json").read_text())
            assert retest["a"]["mean"] == pytest.approx(seed0["retest"]["trained"]["mean"])
            assert retest["p_adjusted"] is None or retest["p_adjusted"] >= retest["p"]


def test_figures_exist_and_are_pngs(tiny):
    out, report = tiny
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report.read_text())
    for must in ("figures/qtable_learning_curves.png", "figures/qtable_late_phase.png", "figures/qtable_paths.png",
                 "figures/sweep.png", "figures/dqn_compare.png"):
        assert must in links
    for link in links:
        data = (out / link).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 1000, link


def test_second_call_reuses_every_finished_unit(tiny):
    out, _ = tiny
    before = units(out)
    metrics = out / next(u["out"] for u in before.values() if u["meta"]["stage"] == "qtable") / "metrics.json"
    mtime = metrics.stat().st_mtime_ns
    reproduce.main(["--scale", "tiny", "--out", str(out), "--quiet", "--workers", "0"])
    after = units(out)
    assert all(after[n]["status"] == "reused" for n, u in before.items() if u["status"] == "done")
    assert metrics.stat().st_mtime_ns == mtime
    text = (out / "REPORT.md").read_text()
    assert "| qtable | 6 | 6 | 0 | 6 | 0 |" in text
    # the time each unit took when it ran is kept by the invocations that reuse it, and summed per stage
    for name, u in before.items():
        assert u["ran_s"] == u["wall_s"] > 0 and after[name]["ran_s"] == u["wall_s"] and after[name]["wall_s"] == 0
    ran = sum(u["wall_s"] for u in before.values() if u["meta"]["stage"] == "qtable")
    assert f"| qtable | 6 | 6 | 0 | 6 | 0 | 0 | 0.0 | {ran:.1f} |" in text
    reproduce.main(["--scale", "tiny", "--out", str(out), "--quiet", "--record-only"])
    assert all(r["ran_s"] == before[n]["wall_s"] for n, r in units(out).items())


def test_interrupted_unit_resumes_from_its_checkpoint(tiny):
    out, _ = tiny
    unit = units(out)["qtable/pf-s1"]
    run = out / unit["out"]
    (run / "metrics.json").unlink()  # as if the process died after its last checkpoint
    reproduce.main(["--scale", "tiny", "--out", str(out), "--quiet", "--stages", "qtable", "--workers", "0"])
    after = units(out)
    assert after["qtable/pf-s1"]["status"] == "done"
    assert all(u["status"] == "reused" for n, u in after.items() if n != "qtable/pf-s1" and
               u["meta"]["stage"] == "qtable")
    assert f"--resume {run}" in (run / "unit.log").read_text()
    # the stages not run this time keep their records, so the report still covers them
    assert {u["meta"]["stage"] for u in after.values() if u["status"] == "earlier"} == {"sweep", "neat", "dqn"}
    assert "## 4. DQN" in (out / "REPORT.md").read_text() and "Stage not run" not in (out / "REPORT.md").read_text()


def test_help_hides_the_test_scale(capsys):
    with pytest.raises(SystemExit):
        reproduce.main(["--help"])
    text = capsys.readouterr().out
    assert "quick" in text and "tiny" not in text
    flat = " ".join(text.split())
    assert "(default: paper)" in flat and "(default: the scale's)" in flat
    assert not re.search(r"\(default: [^)]*\) \(default:", flat)  # each flag says its default once


@pytest.mark.parametrize("argv, words", [
    (["--seeds", "0"], "--seeds"),
    (["--seeds", "two"], "--seeds"),
    (["--seed", "-1"], "--seed"),
    (["--workers", "-1"], "--workers"),
    (["--scale", "huge"], "--scale"),
    (["--stages", "bogus"], "--stages"),
    (["--quick", "--scale", "paper"], "--quick"),
])
def test_bad_flags_exit_2_with_one_line(capsys, tmp_path, argv, words):
    with pytest.raises(SystemExit) as exc:
        reproduce.main([*argv, "--out", str(tmp_path / "results")])
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1 and words in err[0]
    assert not (tmp_path / "results").exists()


def test_out_that_is_a_file_exits_2(capsys, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    with pytest.raises(SystemExit) as exc:
        reproduce.main(["--scale", "tiny", "--out", str(blocker)])
    assert exc.value.code == 2 and "--out" in capsys.readouterr().err


def test_cli_bad_input_exit_code_2_no_traceback():
    proc = subprocess.run([sys.executable, "-m", "trainers.reproduce", "--seeds", "0"], capture_output=True,
                          text=True, cwd=ROOT)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_an_interrupted_reproduction_leaves_its_record_and_a_report_of_what_finished(tmp_path, monkeypatch):
    from trainers import experiments, report

    out, real, calls = tmp_path / "cut", experiments.run_unit, []

    def killed_at_the_third_unit(unit, *args):
        calls.append(unit.name)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(unit, *args)

    monkeypatch.setattr(experiments, "run_unit", killed_at_the_third_unit)
    with pytest.raises(KeyboardInterrupt) as stopped:
        reproduce.main(["--scale", "tiny", "--stages", "qtable", "--out", str(out), "--quiet", "--workers", "0"])
    assert "units.json" in str(stopped.value) and (  # the one line `python -m` prints names the resume command
        f"continue with: python -m trainers.reproduce --scale tiny --stages qtable --out {out}") in str(stopped.value)
    recorded = units(out)
    assert [u["status"] for u in recorded.values()] == ["done", "done"] + ["pending"] * 4
    assert all(recorded[n]["wall_s"] > 0 for n in calls[:2])
    text = report.write(out).read_text()
    assert "| qtable | 6 | 2 | 2 | 0 | 0 | 4 |" in text and "Units without results" not in text
    # --record-only runs nothing: it records what finished and writes the report of those
    monkeypatch.undo()
    reproduce.main(["--scale", "tiny", "--stages", "qtable", "--out", str(out), "--quiet", "--record-only"])
    assert [u["status"] for u in units(out).values()] == ["reused", "reused"] + ["pending"] * 4
    assert "| qtable | 6 | 2 | 0 | 2 | 0 | 4 |" in (out / "REPORT.md").read_text()


# ---- what a reproduction reuses ------------------------------------------------------------------------------
def one_qtable_unit(out: Path, *scale: str) -> None:
    reproduce.main([*scale, "--stages", "qtable", "--seeds", "1", "--out", str(out), "--quiet", "--workers", "0"])


def expect_refusal(capsys, argv, *words) -> None:
    with pytest.raises(SystemExit) as exc:
        reproduce.main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1 and all(w in err[0] for w in words), err


def test_a_scale_never_reuses_the_runs_of_another_scale(tmp_path, capsys):
    out = tmp_path / "r"
    one_qtable_unit(out, "--scale", "tiny")
    metrics = out / "qtable" / "none-s0" / "metrics.json"
    made = metrics.read_bytes()
    # the paper scale's unit has other flags than the tiny run in its directory: refused, nothing run or written
    expect_refusal(capsys, ["--stages", "qtable", "--seeds", "1", "--out", str(out), "--quiet", "--workers", "0"],
                   "qtable/", "--episodes 150 -> (absent)", "--rerun-mismatched")
    assert metrics.read_bytes() == made and json.loads((out / "units.json").read_text())["scale"] == "tiny"
    # the same scale again reuses it
    one_qtable_unit(out, "--scale", "tiny")
    assert {u["status"] for u in units(out).values()} == {"reused"}


def test_rerun_mismatched_runs_the_unit_again_from_scratch(tmp_path):
    out = tmp_path / "r"
    one_qtable_unit(out, "--scale", "tiny")
    reproduce.main(["--scale", "tiny", "--stages", "qtable", "--seeds", "1", "--out", str(out), "--quiet",
                    "--workers", "0"])
    record = json.loads((out / "qtable" / "none-s0" / "unit.json").read_text())
    record["argv"] = [*record["argv"], "--episodes", "99"]  # as if another scale had made it
    (out / "qtable" / "none-s0" / "unit.json").write_text(json.dumps(record))
    reproduce.main(["--scale", "tiny", "--stages", "qtable", "--seeds", "1", "--out", str(out), "--quiet",
                    "--workers", "0", "--rerun-mismatched"])
    assert units(out)["qtable/none-s0"]["status"] == "done"
    assert json.loads((out / "qtable" / "none-s0" / "config.json").read_text())["episodes"] == 150


def test_runs_of_unknown_provenance_are_not_reused(tmp_path, capsys):
    out = tmp_path / "r"
    one_qtable_unit(out, "--scale", "tiny")
    (out / "qtable" / "none-s0" / "unit.json").unlink()  # a directory some other command filled
    expect_refusal(capsys, ["--scale", "tiny", "--stages", "qtable", "--seeds", "1", "--out", str(out), "--quiet",
                            "--workers", "0"], "unit.json is missing")


def test_one_out_holds_one_scale(tmp_path, capsys):
    out = tmp_path / "r"
    one_qtable_unit(out, "--scale", "tiny")
    expect_refusal(capsys, ["--quick", "--stages", "sweep", "--out", str(out), "--quiet", "--workers", "0"],
                   "stage qtable at scale 'tiny'", "'quick'")
    from trainers import report

    plan = json.loads((out / "units.json").read_text())
    plan["units"][0]["scale"] = "quick"
    (out / "units.json").write_text(json.dumps(plan))
    with pytest.raises(report.RunError, match="scales"):
        report.build(out)


@pytest.mark.parametrize("content", ["[]", '{"scale": "tiny"}', '{"scale": "tiny", "units": [{"name": 3}]}', "{"])
def test_a_malformed_units_record_is_one_line(tmp_path, capsys, content):
    out = tmp_path / "r"
    out.mkdir()
    (out / "units.json").write_text(content)
    expect_refusal(capsys, ["--scale", "tiny", "--stages", "qtable", "--seeds", "1", "--out", str(out), "--quiet",
                            "--workers", "0"], "units.json")


def test_a_failed_unit_is_reported_with_the_trainers_own_reason(tmp_path):
    from trainers import experiments

    unit = experiments.Unit("qtable/bad", "qtable", ["--episodes", "0"], tmp_path / "bad")
    [result] = experiments.run_units([unit], progress=False, retries=0).values()
    assert result["status"] == "failed" and "exited with 2" in result["error"] and "--episodes" in result["error"]
