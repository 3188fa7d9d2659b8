"""The Kalman filter reference and the EKF on the radar model (torchpf.kalman)."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import simulate_radar_track

from torchpf import KalmanFilter
from torchpf.kalman import check_model
from torchpf.models import (
    AdditiveGaussianDynamics,
    GaussianPrior,
    LinearGaussianDynamics,
    RangeBearingObservation,
    StateSpaceModel,
)


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def test_kalman_evidence_equals_the_joint_gaussian_density(random_walk, simulate):
    # z_1..T of the random walk are jointly Gaussian: Cov(z_s, z_t) = (P0 + min(s, t) Q) I + R I [s = t].
    p0, q, r = 0.07**2, 0.07**2, 0.05**2
    model = random_walk(dtype=torch.float64)
    _, obs = simulate(6, 3, _gen(0), dtype=torch.float64)
    _, state = KalmanFilter(model).run(obs)
    t = torch.arange(6, dtype=torch.float64)
    cov_t = p0 + q * torch.minimum(t[:, None], t[None, :]) + r * torch.eye(6, dtype=torch.float64)
    for row in range(3):
        exact = sum(torch.distributions.MultivariateNormal(torch.zeros(6, dtype=torch.float64), cov_t)
                    .log_prob(obs[:, row, k]) for k in range(2))
        assert float(state.log_evidence[row]) == pytest.approx(float(exact), abs=1e-6)  # sigmas stored in float32


def test_kalman_batched_equals_row_by_row_and_reset_keeps_other_rows(random_walk, simulate):
    model = random_walk(dtype=torch.float64)
    _, obs = simulate(10, 4, _gen(1), dtype=torch.float64)
    kf = KalmanFilter(model)
    means, state = kf.run(obs)
    for row in range(4):
        m, s = kf.run(obs[:, row : row + 1])
        assert torch.allclose(m[:, 0], means[:, row]) and torch.allclose(s.cov[0], state.cov[row])
    mask = torch.tensor([True, False, False, True])
    after = kf.reset(state, mask, observation=obs[0])
    for old, new in zip(state, after):
        assert torch.equal(old[~mask], new[~mask])
    assert torch.allclose(after.mean[mask], means[0, mask])


def test_kalman_skips_a_nan_observation_and_counts_it(random_walk, simulate):
    model = random_walk()
    _, obs = simulate(6, 2, _gen(2))
    obs = obs.clone()
    obs[3, 0, 1] = math.nan
    means, state = KalmanFilter(model).run(obs)
    assert torch.isfinite(means).all() and torch.isfinite(state.log_evidence).all()
    assert state.collapses.tolist() == [1, 0]


def test_kalman_gradient_is_autograd_through_the_filter(random_walk, simulate):
    model = random_walk(learnable_obs=True, dtype=torch.float64)
    _, obs = simulate(8, 2, _gen(3), dtype=torch.float64)
    param = model.observation.scale.log
    _, state = KalmanFilter(model).run(obs)
    state.log_evidence.sum().backward()
    eps = 1e-6
    with torch.no_grad():
        param += eps
        up = KalmanFilter(model).run(obs)[1].log_evidence.sum()
        param -= 2 * eps
        down = KalmanFilter(model).run(obs)[1].log_evidence.sum()
        param += eps
    assert float(param.grad) == pytest.approx(float((up - down) / (2 * eps)), rel=1e-5)


def test_ekf_tracks_on_the_radar_model():
    model, states, obs = simulate_radar_track(40, 64, _gen(4))
    means, state = KalmanFilter(model).run(obs)
    rmse = lambda m: float(((m - states) ** 2).sum(-1).mean().sqrt())  # noqa: E731
    naive = model.observation.invert(obs)
    assert rmse(means) < 0.6 * rmse(naive), (rmse(means), rmse(naive))
    assert int(state.collapses.sum()) == 0 and torch.isfinite(state.log_evidence).all()


def test_ekf_handles_bearings_across_pi():
    # a target moving along the negative x-axis, so its true bearing flips between +pi and -pi
    start = torch.tensor([-5.0, 0.0])
    model = StateSpaceModel(GaussianPrior(start, 0.07), LinearGaussianDynamics(2, 0.07),
                            RangeBearingObservation(0.07, 0.05))
    g = _gen(5)
    x = start.expand(16, 2)
    xs, zs = [], []
    for _ in range(25):
        x = x + 0.07 * torch.randn(16, 2, generator=g)
        xs.append(x)
        zs.append(model.observation.sample(x, generator=g))
    means, _ = KalmanFilter(model).run(torch.stack(zs))
    assert float(((means - torch.stack(xs)) ** 2).sum(-1).mean().sqrt()) < 0.2


def test_a_model_without_a_gaussian_form_is_refused_in_one_line():
    model = StateSpaceModel(GaussianPrior(torch.zeros(2), 1.0),
                            AdditiveGaussianDynamics(lambda s, u: s.sin(), 2, 0.1),  # no jacobian
                            RangeBearingObservation(0.07, 0.05))
    with pytest.raises(ValueError, match=r"lacks dynamics\.jacobian\(\)"):
        KalmanFilter(model)
    check_model(StateSpaceModel(GaussianPrior(torch.zeros(2), 1.0), LinearGaussianDynamics(2, 0.1),
                                RangeBearingObservation(0.07, 0.05)))  # the EKF's model passes


def test_prior_moments_start_the_filter(random_walk):
    model = random_walk()
    mean, cov = model.prior.moments((3, 2))
    assert mean.shape == (3, 2, 2) and cov.shape == (3, 2, 2, 2)
    state = KalmanFilter(model).init((3, 2))
    assert torch.equal(state.mean, mean) and torch.equal(state.cov, cov)


# ---- the gate, failed controls and dtypes ---------------------------------------------------------------
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_kalman_gate_skips_an_outlier_reading_counts_it_and_stays_finite(random_walk, dtype):
    kf = KalmanFilter(random_walk(dtype=dtype))
    state = kf.init((3,), observation=torch.zeros(3, 2, dtype=dtype))
    before = kf.predict(state)
    z = torch.tensor([[0.01, 0.0], [1e30, 0.0], [0.0, 0.7]], dtype=dtype)  # 0.7: 7.4 sigma of S
    after = kf.update(before, z)
    assert after.collapses.tolist() == [0, 1, 1]
    assert torch.isfinite(after.mean).all() and torch.isfinite(after.log_evidence).all()
    assert torch.equal(after.mean[1:], before.mean[1:]) and torch.equal(after.log_evidence[1:], before.log_evidence[1:])
    ungated = KalmanFilter(random_walk(dtype=dtype), gate=None).update(before, z)
    assert ungated.collapses[2] == 0 and ungated.mean[2, 1] > 0.1  # without the gate the 7.4-sigma reading is taken


def test_kalman_non_finite_control_keeps_the_row_and_counts_a_collapse(random_walk):
    kf = KalmanFilter(random_walk(dtype=torch.float64))
    state = kf.init((2,), observation=torch.zeros(2, 2, dtype=torch.float64))
    control = torch.tensor([[0.1, 0.0], [float("nan"), 0.0]], dtype=torch.float64)
    after = kf.step(state, torch.zeros(2, 2, dtype=torch.float64), control)
    assert after.collapses.tolist() == [0, 1] and torch.isfinite(after.mean).all()
    assert torch.equal(after.mean[1], kf.update(state, torch.zeros(2, 2, dtype=torch.float64)).mean[1])


def test_kalman_promotes_a_control_of_another_dtype(random_walk):
    kf = KalmanFilter(random_walk())                          # float32
    state = kf.init((2,), observation=torch.zeros(2, 2))
    after = kf.step(state, torch.zeros(2, 2), torch.ones(2, 2, dtype=torch.float64))
    assert after.mean.dtype == torch.float32 and torch.isfinite(after.mean).all()


@pytest.mark.parametrize("gate", [0.0, -1.0, float("nan"), True, "7"])
def test_kalman_bad_gate_is_refused_by_value(random_walk, gate):
    with pytest.raises(ValueError, match="gate"):
        KalmanFilter(random_walk(), gate=gate)


def test_kalman_restarts_from_a_reading_prior_where_a_reading_fails_the_gate():
    # the car's per-radar model: its prior is drawn around a reading, so a wall that appears 200 px off the
    # prediction restarts that radar's filter at the reading instead of being ignored until the gate opens
    from envs.car import FASTER, CarEnv

    env = CarEnv(batch_size=[1], seed=0)
    model = env.state_space_model("radar")
    kf = KalmanFilter(model)
    td = env.reset()
    state = kf.init((1, 5), observation=model.measurement(td))
    td["action"] = torch.tensor([FASTER])
    reading = td["observation"].clone()
    reading[0, 0] = reading[0, 0] + 200.0
    after = kf.step(state, reading.unsqueeze(-1), model.control(td))
    assert after.collapses[0, 0] == 1 and float(after.mean[0, 0, 0]) == pytest.approx(float(reading[0, 0]))
