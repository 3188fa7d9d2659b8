"""The filter study's phase classification and error statistics on a constructed drive."""

import math

import torch

from envs.car import FASTER, LEFT, RIGHT
from trainers.filter_study import (
    APPROACH,
    NO_PHASE,
    PHASES,
    STRAIGHT,
    TURNING,
    classify_phases,
    error_stats,
    steps_since_turn,
)


def test_phases_lag_and_error_statistics_on_a_constructed_drive():
    # three cars, five steps. Car 0 turns left twice (a bend at step 2), then unwinds; car 1 weaves (left,
    # right: no bend), then bends right; car 2 turns left every third step (never 20 deg within 3 steps).
    # Only the front reading (index 2) matters for the approach phase.
    action = torch.tensor([[LEFT, LEFT, LEFT], [LEFT, RIGHT, FASTER], [RIGHT, RIGHT, FASTER],
                           [FASTER, RIGHT, LEFT], [FASTER, FASTER, FASTER]])
    true = torch.full((6, 3, 5), 100.0)
    true[:, 0, 2] = torch.tensor([200.0, 140.0, 120.0, 130.0, 100.0, 90.0])
    true[:, 1, 2] = torch.tensor([300.0, 290.0, 140.0, 130.0, 140.0, 145.0])
    true[:, 2, 2] = 300.0
    phases = classify_phases(action, true, wall_px=150.0)
    assert phases.tolist() == [[NO_PHASE] * 3, [APPROACH, STRAIGHT, STRAIGHT], [TURNING, APPROACH, STRAIGHT],
                               [STRAIGHT, APPROACH, STRAIGHT], [APPROACH, TURNING, STRAIGHT],
                               [APPROACH, TURNING, STRAIGHT]]
    assert steps_since_turn(action).tolist() == [[NO_PHASE] * 3, [NO_PHASE] * 3, [0, NO_PHASE, NO_PHASE],
                                                 [1, NO_PHASE, NO_PHASE], [2, 0, NO_PHASE], [3, 0, NO_PHASE]]

    # errors: radar 0 alternates +-2 from reading to reading, radar 1 is +4 throughout (a pure bias), the
    # rest exact; car 1's last reading is invalid and carries a huge error that must not count
    t = torch.arange(6).unsqueeze(-1) + torch.arange(3)
    err = torch.zeros(6, 3, 5)
    err[:, :, 0] = 2.0 * (-1.0) ** t
    err[:, :, 1] = 4.0
    err[5, 1] = 1e6
    valid = torch.ones(6, 3, dtype=torch.bool)
    valid[5, 1] = False
    out = error_stats(true + err, true, valid, phases, PHASES)
    assert (out["approach"]["n"], out["straight"]["n"], out["turning"]["n"]) == (5, 7, 2)
    assert out["all"]["n"] == 14  # the reset readings (no phase) and the invalid one are left out
    for name in (*PHASES, "all"):
        s = out[name]
        assert s["rmse"][:3] == [2.0, 4.0, 0.0] and s["bias"][1] == 4.0 and s["std"][1] == 0.0
        assert math.isclose(s["rmse_mean"], math.sqrt((4 + 16) / 5))
    assert math.isclose(out["approach"]["bias"][0], -2.0 / 5)  # -2 +2 -2 (car 0), -2 +2 (car 1)
    assert math.isclose(out["all"]["bias_share"], (16 + (4 / 14) ** 2) / 20)
    assert out["all"]["autocorrelation"][0] < -0.9  # alternating signs
    assert out["all"]["slope"][2] == 1.0  # the front estimate is exact


def test_a_study_runs_malformed_source_record_is_one_line(tmp_path, capsys):
    from tests.cli_exit import expect_one_line_exit
    from trainers import filter_study

    for content in ('{"source": "nosuch"}', '{"arm": "rw"}', "[1]", "{"):
        (tmp_path / filter_study.SOURCE_FILE).write_text(content)
        line = expect_one_line_exit(capsys, filter_study.neat_unit, filter_study.PROG, ["--resume", str(tmp_path)])
        assert filter_study.SOURCE_FILE in line, line
