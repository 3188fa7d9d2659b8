"""The filter study's phase classification and error statistics on a constructed drive."""

import math

import torch

from envs.car import FASTER, LEFT, RIGHT, SLOWER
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
    # two cars, four steps; only the front reading (index 2) matters for the phases
    action = torch.tensor([[LEFT, SLOWER], [FASTER, FASTER], [FASTER, RIGHT], [FASTER, FASTER]])
    true = torch.full((5, 2, 5), 100.0)
    true[:, 0, 2] = torch.tensor([200.0, 140.0, 120.0, 130.0, 100.0])
    true[:, 1, 2] = torch.tensor([300.0, 290.0, 140.0, 130.0, 140.0])
    phases = classify_phases(action, true, wall_px=150.0)
    assert phases.tolist() == [[NO_PHASE, NO_PHASE], [TURNING, STRAIGHT], [APPROACH, APPROACH],
                               [STRAIGHT, TURNING], [APPROACH, STRAIGHT]]
    assert steps_since_turn(action).tolist() == [[NO_PHASE, NO_PHASE], [0, NO_PHASE], [1, NO_PHASE], [2, 0], [3, 1]]

    # errors: radar 0 alternates +-2 (zero mean), radar 1 is +4 throughout (a pure bias), the rest exact;
    # car 1's last reading is invalid and carries a huge error that must not count
    err = torch.zeros(5, 2, 5)
    err[:, :, 0] = torch.tensor([[2.0, -2.0], [-2.0, 2.0], [2.0, -2.0], [-2.0, 2.0], [2.0, -2.0]])
    err[:, :, 1] = 4.0
    err[4, 1] = 1e6
    valid = torch.ones(5, 2, dtype=torch.bool)
    valid[4, 1] = False
    out = error_stats(true + err, true, valid, phases, PHASES)
    assert out["approach"]["n"] == 3 and out["straight"]["n"] == 2 and out["turning"]["n"] == 2
    assert out["all"]["n"] == 7  # the reset readings (no phase) and the invalid one are left out
    for name in (*PHASES, "all"):
        s = out[name]
        assert s["rmse"][:3] == [2.0, 4.0, 0.0] and s["bias"][1] == 4.0 and s["std"][1] == 0.0
        assert math.isclose(s["rmse_mean"], math.sqrt((4 + 16) / 5))
    assert out["approach"]["bias"][0] == 2.0 / 3  # readings (car, t): (0, 2) +2, (1, 2) -2, (0, 4) +2
    assert math.isclose(out["all"]["bias_share"], (16 + (2 / 7) ** 2) / 20)
    assert out["all"]["autocorrelation"][0] < -0.9  # alternating signs
    assert out["all"]["slope"][2] == 1.0  # the front estimate is exact
