"""Exact values for torchpf's pieces: the Kalman filter against the textbook equations computed by hand in
float64, the models' densities, Jacobians and shapes against their formulas, and the messages of their errors.
Written to kill the mutants the behaviour tests let through (``tests/mutate.sh torchpf.kalman`` and the other
modules; docs/MUTATION.md)."""

from __future__ import annotations

import math
import re

import pytest
import torch
from torch import nn

from torchpf import KalmanFilter
from torchpf.kalman import check_model
from torchpf.models import (
    AdditiveGaussianDynamics,
    GaussianObservation,
    GaussianPrior,
    LinearGaussianDynamics,
    LinearGaussianObservation,
    RangeBearingObservation,
    StateSpaceModel,
)

F64 = torch.float64
A = torch.tensor([[1.0, 0.1], [0.0, 0.9]], dtype=F64)
B = torch.tensor([[0.5], [1.0]], dtype=F64)
H = torch.tensor([[1.0, 0.0], [0.5, 1.0], [0.0, 2.0]], dtype=F64)
Q_SIGMA, R_SIGMA = [0.1, 0.2], [0.3, 0.2, 0.4]
PRIOR_MEAN, PRIOR_SIGMA = [1.0, -1.0], [0.5, 0.7]


def in_float64(build):
    """A model built with float64 as the default dtype, so its stored log-sigmas are exact to float64."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(F64)
    try:
        return build()
    finally:
        torch.set_default_dtype(old)


def linear_model() -> StateSpaceModel:
    """A 2-D state with a non-identity transition and control matrix, seen through a 3 x 2 sensor."""
    return in_float64(lambda: StateSpaceModel(
        GaussianPrior(torch.tensor(PRIOR_MEAN), torch.tensor(PRIOR_SIGMA)),
        LinearGaussianDynamics(2, torch.tensor(Q_SIGMA), transition=A, control_matrix=B),
        LinearGaussianObservation(2, torch.tensor(R_SIGMA), matrix=H)))


def diag(sigmas) -> torch.Tensor:
    return torch.diag(torch.tensor(sigmas, dtype=F64) ** 2)


def hand_update(m, p, z, h=H, r=None):
    """The textbook update of one row: mean, covariance and the log-density of z under N(h m, h p h' + r)."""
    r = diag(R_SIGMA) if r is None else r
    s = h @ p @ h.T + r
    k = p @ h.T @ torch.linalg.inv(s)
    innov = z - h @ m
    ll = torch.distributions.MultivariateNormal(h @ m, s).log_prob(z)
    return m + k @ innov, p - k @ s @ k.T, ll


def hand_predict(m, p, u):
    return A @ m + B @ u, A @ p @ A.T + diag(Q_SIGMA)


# ---- the Kalman filter ------------------------------------------------------------------------
def test_kalman_steps_equal_the_textbook_equations():
    kf = KalmanFilter(linear_model())
    g = torch.Generator().manual_seed(0)
    zs = torch.randn(4, 3, 3, generator=g, dtype=F64)  # [T, B, Z]
    us = torch.randn(4, 3, 1, generator=g, dtype=F64)
    means, state = kf.run(zs, us)
    assert means.shape == (4, 3, 2)
    for row in range(3):
        m, p = torch.tensor(PRIOR_MEAN, dtype=F64), diag(PRIOR_SIGMA)
        m, p, evidence = hand_update(m, p, zs[0, row])
        torch.testing.assert_close(means[0, row], m, rtol=0, atol=1e-12)
        for t in range(1, 4):
            m, p = hand_predict(m, p, us[t, row])
            m, p, ll = hand_update(m, p, zs[t, row])
            evidence = evidence + ll
            torch.testing.assert_close(means[t, row], m, rtol=0, atol=1e-12)
        torch.testing.assert_close(state.mean[row], m, rtol=0, atol=1e-12)
        torch.testing.assert_close(state.cov[row], p, rtol=0, atol=1e-12)
        torch.testing.assert_close(state.log_evidence[row], evidence, rtol=0, atol=1e-10)
    assert state.collapses.tolist() == [0, 0, 0] and state.collapses.dtype == torch.long
    assert kf.estimate(state) is state.mean and kf.covariance(state) is state.cov


def test_kalman_predict_only_step_and_init_without_observation():
    kf = KalmanFilter(linear_model())
    state = kf.init((2,))
    torch.testing.assert_close(state.mean, torch.tensor([PRIOR_MEAN] * 2, dtype=F64), rtol=0, atol=0)
    torch.testing.assert_close(state.cov, diag(PRIOR_SIGMA).expand(2, 2, 2), rtol=0, atol=0)
    assert state.log_evidence.tolist() == [0.0, 0.0] and state.log_evidence.dtype == F64
    u = torch.tensor([[1.0], [-2.0]], dtype=F64)
    after = kf.step(state, None, u)
    for row in range(2):
        m, p = hand_predict(state.mean[row], state.cov[row], u[row])
        torch.testing.assert_close(after.mean[row], m, rtol=0, atol=1e-14)
        torch.testing.assert_close(after.cov[row], p, rtol=0, atol=1e-14)
    assert torch.equal(after.log_evidence, state.log_evidence) and torch.equal(after.collapses, state.collapses)
    no_control = kf.step(state, None)
    torch.testing.assert_close(no_control.mean, state.mean @ A.T, rtol=0, atol=1e-14)


def test_kalman_run_over_an_explicit_batch_shape():
    kf = KalmanFilter(linear_model())
    zs = torch.randn(3, 2, 5, 3, generator=torch.Generator().manual_seed(1), dtype=F64)
    means, state = kf.run(zs, batch_shape=(2, 5))
    flat_means, flat_state = kf.run(zs.reshape(3, 10, 3))
    torch.testing.assert_close(means.reshape(3, 10, 2), flat_means, rtol=0, atol=1e-12)
    torch.testing.assert_close(state.log_evidence.reshape(10), flat_state.log_evidence, rtol=0, atol=1e-12)


def test_kalman_nan_reading_leaves_that_row_as_predicted():
    kf = KalmanFilter(linear_model())
    state = kf.init((3,))
    z = torch.tensor([[0.1, 0.2, 0.3], [math.nan, 0.0, 0.0], [0.4, -0.1, math.inf]], dtype=F64)
    after = kf.update(state, z)
    for row in (1, 2):
        assert torch.equal(after.mean[row], state.mean[row]) and torch.equal(after.cov[row], state.cov[row])
        assert after.log_evidence[row].item() == 0.0
    m, p, ll = hand_update(state.mean[0], state.cov[0], z[0])
    torch.testing.assert_close(after.mean[0], m, rtol=0, atol=1e-12)
    torch.testing.assert_close(after.log_evidence[0], ll, rtol=0, atol=1e-12)
    assert after.collapses.tolist() == [0, 1, 1]


def test_kalman_reset_takes_the_fresh_rows_only():
    kf = KalmanFilter(linear_model())
    z = torch.randn(4, 3, generator=torch.Generator().manual_seed(2), dtype=F64)
    state = kf.step(kf.init((4,), observation=z), z)
    mask = torch.tensor([False, True, False, True])
    fresh = kf.reset(state, mask)
    for old, new, init in zip(state, fresh, kf.init((4,))):
        assert torch.equal(new[~mask], old[~mask]) and torch.equal(new[mask], init[mask])
    updated = kf.reset(state, mask.reshape(2, 2), observation=z)  # any mask of B elements
    m, _, _ = hand_update(torch.tensor(PRIOR_MEAN, dtype=F64), diag(PRIOR_SIGMA), z[1])
    torch.testing.assert_close(updated.mean[1], m, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match=re.escape("reset mask must have shape (4,), got (3,)")):
        kf.reset(state, torch.tensor([True, False, True]))


def test_kalman_refuses_mismatched_observations_naming_both_shapes():
    kf = KalmanFilter(linear_model())
    with pytest.raises(ValueError, match=re.escape("observation shape (3, 3) does not match the filter's batch "
                                                   "shape (4,)")):
        kf.update(kf.init((4,)), torch.zeros(3, 3, dtype=F64))


def test_ekf_update_by_hand_with_a_bearing_across_pi():
    """The radar at (1, 2) sees a target at (-2, 2.05): predicted bearing just below pi, reading just above -pi.
    The innovation is the wrapped difference and the Jacobian the range-bearing one."""
    model = in_float64(lambda: StateSpaceModel(GaussianPrior(torch.tensor([-2.0, 2.05]), 0.3),
                                               LinearGaussianDynamics(2, 0.1),
                                               RangeBearingObservation(0.2, 0.1, site=(1.0, 2.0))))
    kf = KalmanFilter(model)
    m, p = torch.tensor([-2.0, 2.05], dtype=F64), torch.eye(2, dtype=F64) * 0.09
    z = torch.tensor([3.0, -math.pi + 0.01], dtype=F64)
    dx, dy = -3.0, 0.05
    r2 = dx * dx + dy * dy
    h = torch.tensor([[dx / math.sqrt(r2), dy / math.sqrt(r2)], [-dy / r2, dx / r2]], dtype=F64)
    bearing = math.atan2(dy, dx)
    innov = torch.tensor([3.0 - math.sqrt(r2), -math.pi + 0.01 - bearing + 2 * math.pi], dtype=F64)
    s = h @ p @ h.T + diag([0.2, 0.1])
    k = p @ h.T @ torch.linalg.inv(s)
    after = kf.update(kf.init(()), z)
    torch.testing.assert_close(after.mean, m + k @ innov, rtol=0, atol=1e-12)
    torch.testing.assert_close(after.cov, p - k @ s @ k.T, rtol=0, atol=1e-12)
    ll = torch.distributions.MultivariateNormal(torch.zeros(2, dtype=F64), s).log_prob(innov)
    torch.testing.assert_close(after.log_evidence, ll, rtol=0, atol=1e-12)


def test_kalman_needs_each_gaussian_piece_and_names_what_is_missing():
    class NoMoments(nn.Module):
        pass

    model = StateSpaceModel(GaussianPrior(torch.zeros(2), 1.0), AdditiveGaussianDynamics(lambda s, u: s, 2, 0.1),
                            GaussianObservation(lambda s: s, 2, 0.1))
    msg = ("the Kalman filter cannot run StateSpaceModel: it lacks dynamics.jacobian(), observation.jacobian() "
           "(a Gaussian prior and differentiable dynamics and sensor); use the particle filter")
    with pytest.raises(ValueError, match=re.escape(msg)):
        KalmanFilter(model)
    model.prior, model.dynamics = NoMoments(), LinearGaussianDynamics(2, 0.1)  # nothing at all; no Jacobian
    with pytest.raises(ValueError, match=re.escape("it lacks prior.moments(), observation.jacobian() (")):
        check_model(model)
    model.prior, model.observation = GaussianPrior(torch.zeros(2), 1.0), NoMoments()
    with pytest.raises(ValueError, match=re.escape("it lacks observation.jacobian(), observation.covariance() (")):
        check_model(model)
    model.observation = LinearGaussianObservation(2, 0.1)
    model.dynamics = NoMoments()
    with pytest.raises(ValueError, match=re.escape("it lacks dynamics.jacobian(), dynamics.covariance() (")):
        check_model(model)
    model.dynamics = LinearGaussianDynamics(2, 0.1)
    check_model(model)


# ---- the models ------------------------------------------------------------------------------
def gen(seed=0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def normal_log_prob(residual, sigma) -> torch.Tensor:
    return torch.distributions.Normal(torch.zeros_like(residual), sigma).log_prob(residual).sum(-1)


@pytest.mark.parametrize("value", [0.0, -1.0, math.nan, math.inf, [], [0.5, 0.0]])
def test_scales_must_be_finite_and_positive(value):
    with pytest.raises(ValueError, match=re.escape(f"process sigma must be finite and > 0, got {value!r}")):
        LinearGaussianDynamics(2, value)


def test_scales_are_stored_as_logs_learnable_or_fixed():
    fixed, learnable = LinearGaussianObservation(2, [0.5, 2.0]), LinearGaussianObservation(2, 0.5, learnable=True)
    assert [n for n, _ in fixed.named_parameters()] == [] and "scale.log" in dict(fixed.named_buffers())
    assert [n for n, _ in learnable.named_parameters()] == ["scale.log"]
    torch.testing.assert_close(fixed.scale(), torch.tensor([0.5, 2.0]))
    torch.testing.assert_close(fixed.scale.log, torch.tensor([0.5, 2.0]).log())


def test_wrap_angle_into_minus_pi_to_pi():
    from torchpf.models import wrap_angle

    a = torch.tensor([0.0, math.pi, -math.pi, 3 * math.pi / 2, -3 * math.pi / 2, 7.0, 0.5], dtype=F64)
    want = torch.tensor([0.0, -math.pi, -math.pi, -math.pi / 2, math.pi / 2, 7.0 - 2 * math.pi, 0.5], dtype=F64)
    torch.testing.assert_close(wrap_angle(a), want, rtol=0, atol=1e-12)


def test_particle_layout_is_particle_last_in_memory():
    from torchpf.models import particle_layout, randn_like_layout

    like = torch.zeros((), dtype=F64)
    t = particle_layout((3, 5, 2), like, gen(1))
    assert t.shape == (3, 5, 2) and t.dtype == F64 and t.transpose(-1, -2).is_contiguous()
    torch.testing.assert_close(t, torch.randn(3, 2, 5, generator=gen(1), dtype=F64).transpose(-1, -2), rtol=0, atol=0)
    empty = particle_layout((4, 3), like, noise=False)
    assert empty.shape == (4, 3) and empty.transpose(-1, -2).is_contiguous()
    # standard normals in the layout of what they are added to
    same_layout = randn_like_layout(t, gen(2))
    assert same_layout.transpose(-1, -2).is_contiguous()
    torch.testing.assert_close(same_layout, particle_layout((3, 5, 2), like, gen(2)), rtol=0, atol=0)
    dense = torch.zeros(3, 5, 2)
    torch.testing.assert_close(randn_like_layout(dense, gen(3)), torch.randn(3, 5, 2, generator=gen(3)), rtol=0, atol=0)
    flat = torch.zeros(5)
    torch.testing.assert_close(randn_like_layout(flat, gen(4)), torch.randn(5, generator=gen(4)), rtol=0, atol=0)


def test_gaussian_log_prob_against_torch_distributions():
    from torchpf.models import gaussian_log_prob

    r = torch.randn(4, 6, 3, generator=gen(5), dtype=F64)
    sigma = torch.tensor([0.5, 1.5, 2.0], dtype=F64)
    torch.testing.assert_close(gaussian_log_prob(r, sigma), normal_log_prob(r, sigma), rtol=0, atol=1e-12)
    scalar = torch.tensor(0.7, dtype=F64)
    torch.testing.assert_close(gaussian_log_prob(r, scalar), normal_log_prob(r, scalar.expand(3)), rtol=0, atol=1e-12)


def test_prior_samples_moments_and_covariance():
    prior = GaussianPrior([1.0, -2.0], [0.5, 3.0])
    assert prior.state_dim == 2
    x = prior.sample((3, 4), gen(6))
    eps = torch.randn(3, 2, 4, generator=gen(6)).transpose(-1, -2)
    torch.testing.assert_close(x, torch.tensor([1.0, -2.0]) + torch.tensor([0.5, 3.0]) * eps)
    assert x.transpose(-1, -2).is_contiguous()
    one = prior.sample((), gen(7))
    torch.testing.assert_close(one, torch.tensor([1.0, -2.0]) + torch.tensor([0.5, 3.0]) * torch.randn(2,
                                                                                                generator=gen(7)))
    torch.testing.assert_close(prior.covariance(), torch.diag(torch.tensor([0.25, 9.0])))
    mean, cov = prior.moments((2, 3))
    assert mean.shape == (2, 3, 2) and cov.shape == (2, 3, 2, 2)
    torch.testing.assert_close(mean[1, 2], torch.tensor([1.0, -2.0]))
    torch.testing.assert_close(cov[0, 1], torch.diag(torch.tensor([0.25, 9.0])))
    mean[0, 0, 0] = 99.0  # moments are copies: the filter may write into them
    cov[0, 0, 0, 0] = 99.0
    assert prior.mean[0].item() == 1.0 and prior.moments(())[1][0, 0].item() == pytest.approx(0.25)
    assert torch.equal(GaussianPrior([1.0, -2.0], 2.0).covariance(), torch.diag(torch.tensor([4.0, 4.0])))


def test_dynamics_sample_mean_covariance_and_checks():
    f = AdditiveGaussianDynamics(lambda s, u: 2 * s + (0 if u is None else u.unsqueeze(-2)), 2, [0.1, 0.3])
    s = torch.randn(3, 5, 2, generator=gen(8))
    u = torch.randn(3, 2, generator=gen(9))
    torch.testing.assert_close(f.mean(s, u), 2 * s + u.unsqueeze(-2))
    torch.testing.assert_close(f.sample(s, u, gen(10)),
                               2 * s + u.unsqueeze(-2)
                               + torch.tensor([0.1, 0.3]) * torch.randn(3, 5, 2, generator=gen(10)))
    torch.testing.assert_close(f.covariance(), torch.diag(torch.tensor([0.01, 0.09])))
    with pytest.raises(NotImplementedError, match=re.escape("AdditiveGaussianDynamics has no Jacobian: the Kalman "
                                                            "filter needs LinearGaussianDynamics")):
        f.jacobian(s, None)
    for bad in (0, -2):
        with pytest.raises(ValueError, match=re.escape(f"state_dim must be a positive int, got {bad!r}")):
            AdditiveGaussianDynamics(lambda s, u: s, bad, 0.1)


def test_linear_dynamics_by_hand_and_checks():
    dyn = in_float64(lambda: LinearGaussianDynamics(2, 0.1, transition=A, control_matrix=B))
    s = torch.randn(3, 4, 2, generator=gen(11), dtype=F64)
    u = torch.randn(3, 1, generator=gen(12), dtype=F64)
    torch.testing.assert_close(dyn.mean(s, u), s @ A.T + (u @ B.T).unsqueeze(-2), rtol=0, atol=1e-14)
    torch.testing.assert_close(dyn.mean(s[:, 0], u), s[:, 0] @ A.T + u @ B.T, rtol=0, atol=1e-14)  # KF: no N dim
    torch.testing.assert_close(dyn.mean(s, None), s @ A.T, rtol=0, atol=1e-14)
    assert torch.equal(dyn.jacobian(s[:, 0], u), A.expand(3, 2, 2))
    eye = LinearGaussianDynamics(2, 0.1)
    torch.testing.assert_close(eye.mean(s.float(), u.float().expand(3, 2)), (s + u.unsqueeze(-2)).float())
    assert torch.equal(eye.jacobian(s[:, 0], None), torch.eye(2).expand(3, 2, 2))
    with pytest.raises(ValueError, match=re.escape("transition must be [2, 2], got shape (2, 3)")):
        LinearGaussianDynamics(2, 0.1, transition=torch.zeros(2, 3))
    for bad in (torch.zeros(3, 1), torch.zeros(2)):
        with pytest.raises(ValueError, match=re.escape(f"control_matrix must be [2, C], got shape {tuple(bad.shape)}")):
            LinearGaussianDynamics(2, 0.1, control_matrix=bad)


def test_observations_by_hand_and_checks():
    obs = GaussianObservation(lambda s: s[..., :1] * 3, 1, 0.5)
    s = torch.randn(2, 4, 2, generator=gen(13))
    z = torch.tensor([[0.3], [-1.0]])
    torch.testing.assert_close(obs.predict(s), s[..., :1] * 3)
    torch.testing.assert_close(obs.log_likelihood(z, s), normal_log_prob(z.unsqueeze(-2) - 3 * s[..., :1],
                                                                         torch.tensor([0.5])))
    torch.testing.assert_close(obs.sample(s, gen(14)), 3 * s[..., :1] + 0.5 * torch.randn(2, 4, 1, generator=gen(14)))
    torch.testing.assert_close(obs.covariance(), torch.tensor([[0.25]]))
    with pytest.raises(ValueError, match=re.escape("observation must have last dim 1, got shape (2, 2)")):
        obs.log_likelihood(torch.zeros(2, 2), s)
    with pytest.raises(NotImplementedError, match=re.escape("GaussianObservation has no Jacobian: the (extended) "
                                                            "Kalman filter needs jacobian(states) -> [*B, Z, D]")):
        obs.jacobian(s)
    with pytest.raises(ValueError, match=re.escape("obs_dim must be a positive int, got 0")):
        GaussianObservation(lambda s: s, 0, 0.5)


@pytest.mark.parametrize("learnable", [False, True])
def test_linear_observation_likelihood_equals_the_density(learnable):
    s = torch.randn(2, 6, 3, generator=gen(15), dtype=F64)
    z = torch.randn(2, 3, generator=gen(16), dtype=F64)
    sigma = torch.tensor([0.5, 1.5, 0.8], dtype=F64)
    ident = in_float64(lambda: LinearGaussianObservation(3, sigma, learnable=learnable))
    torch.testing.assert_close(ident.log_likelihood(z, s), normal_log_prob(z.unsqueeze(-2) - s, sigma), rtol=0,
                               atol=1e-12)
    with torch.no_grad():
        torch.testing.assert_close(ident.log_likelihood(z, s), normal_log_prob(z.unsqueeze(-2) - s, sigma), rtol=0,
                                   atol=1e-12)
    m = torch.tensor([[1.0, 0.0, 2.0], [0.0, -1.0, 0.5]], dtype=F64)
    general = in_float64(lambda: LinearGaussianObservation(3, sigma[:2], matrix=m, learnable=learnable))
    torch.testing.assert_close(general.log_likelihood(z[:, :2], s),
                               normal_log_prob(z[:, :2].unsqueeze(-2) - s @ m.T, sigma[:2]), rtol=0, atol=1e-12)
    assert torch.equal(general.jacobian(s[:, 0]), m.expand(2, 2, 3))
    assert torch.equal(ident.jacobian(s[:, 0]), torch.eye(3, dtype=F64).expand(2, 3, 3))
    with pytest.raises(ValueError, match=re.escape("observation must have last dim 3, got shape (2, 2)")):
        ident.log_likelihood(z[:, :2], s)
    with pytest.raises(ValueError, match=re.escape("observation matrix must be [Z, 3], got shape (2, 2)")):
        LinearGaussianObservation(3, 0.5, matrix=torch.zeros(2, 2))
    with pytest.raises(ValueError, match=re.escape("observation matrix must be [Z, 3], got shape (3,)")):
        LinearGaussianObservation(3, 0.5, matrix=torch.zeros(3))


def test_learnable_identity_likelihood_has_the_scale_gradient():
    ident = in_float64(lambda: LinearGaussianObservation(2, [0.5, 2.0], learnable=True))
    s = torch.randn(3, 4, 2, generator=gen(17), dtype=F64)
    z = torch.randn(3, 2, generator=gen(18), dtype=F64)
    ident.log_likelihood(z, s).sum().backward()
    sigma = torch.tensor([0.5, 2.0], dtype=F64, requires_grad=True)
    normal_log_prob(z.unsqueeze(-2) - s, sigma).sum().backward()
    torch.testing.assert_close(ident.scale.log.grad, sigma.grad * sigma.detach(), rtol=0, atol=1e-12)


def test_range_bearing_by_hand():
    radar = in_float64(lambda: RangeBearingObservation(0.2, 0.1, site=(1.0, -2.0)))
    s = torch.tensor([[[4.0, 2.0, 9.0], [1.0, -5.0, 0.0], [-2.0, -2.0, 1.0]]], dtype=F64)  # [1, 3, 3]
    want = torch.tensor([[[5.0, math.atan2(4.0, 3.0)], [3.0, -math.pi / 2], [3.0, math.pi]]], dtype=F64)
    torch.testing.assert_close(radar.predict(s), want, rtol=0, atol=1e-12)
    z = torch.tensor([[5.5, -math.pi + 0.05]], dtype=F64)
    wrapped = torch.remainder(-math.pi + 0.05 - want[..., 1] + math.pi, 2 * math.pi) - math.pi
    r = torch.stack([5.5 - want[..., 0], wrapped], -1)
    torch.testing.assert_close(radar.residual(z.unsqueeze(-2), want), r, rtol=0, atol=1e-12)
    assert abs(float(r[0, 2, 1]) - 0.05) < 1e-12  # across pi: a small residual, not 2 pi - 0.05
    sigma = torch.tensor([0.2, 0.1], dtype=F64)
    torch.testing.assert_close(radar.log_likelihood(z, s), normal_log_prob(r, sigma), rtol=0, atol=1e-12)
    torch.testing.assert_close(GaussianObservation.log_likelihood(radar, z, s), normal_log_prob(r, sigma), rtol=0,
                               atol=1e-12)
    torch.testing.assert_close(radar.invert(want[0]), torch.tensor([[4.0, 2.0], [1.0, -5.0], [-2.0, -2.0]],
                                                                   dtype=F64), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match=re.escape("range-bearing observation must have last dim 2, got shape (1, 3)")):
        radar.log_likelihood(torch.zeros(1, 3, dtype=F64), s)
    with pytest.raises(ValueError, match=re.escape("radar site must be (x, y), got (1.0, 2.0, 3.0)")):
        RangeBearingObservation(0.2, 0.1, site=(1.0, 2.0, 3.0))


def test_range_bearing_jacobian_against_autograd_and_padded():
    radar = in_float64(lambda: RangeBearingObservation(0.2, 0.1, site=(1.0, -2.0)))
    x = torch.tensor([[4.0, 2.0, 9.0], [0.5, -1.0, 3.0]], dtype=F64)
    jac = radar.jacobian(x)
    assert jac.shape == (2, 2, 3)
    for row in range(2):
        auto = torch.autograd.functional.jacobian(radar.predict, x[row])
        torch.testing.assert_close(jac[row], auto, rtol=0, atol=1e-12)
    assert torch.equal(jac[..., 2], torch.zeros(2, 2, dtype=F64))
    at_site = radar.jacobian(torch.tensor([1.0, -2.0], dtype=F64))
    assert torch.isfinite(at_site).all() and torch.equal(at_site, torch.zeros(2, 2, dtype=F64))
    near = radar.jacobian(torch.tensor([1.0 + 1e-7, -2.0], dtype=F64))  # r^2 = 1e-14 is floored at 1e-12
    torch.testing.assert_close(near, torch.tensor([[1e-7 / 1e-6, 0.0], [0.0, 1e-7 / 1e-12]], dtype=F64), rtol=1e-8,
                               atol=0)  # (1 + 1e-7) - 1 is 1e-7 to 1e-9


def test_state_space_model_delegates_and_its_hooks():
    model = StateSpaceModel(GaussianPrior(torch.zeros(2), 0.5), LinearGaussianDynamics(2, 0.1),
                            LinearGaussianObservation(2, 0.2), observation_key="radar", batch_shape=[5])
    assert model.state_dim == 2 and model.batch_shape == torch.Size([5]) and model.observation_key == "radar"
    x = model.sample_prior((3,), 4, gen(19))
    torch.testing.assert_close(x, model.prior.sample((3, 4), gen(19)), rtol=0, atol=0)
    torch.testing.assert_close(model.propagate(x, None, gen(20)), model.dynamics.sample(x, None, gen(20)), rtol=0,
                               atol=0)
    z = torch.randn(3, 2, generator=gen(21))
    torch.testing.assert_close(model.log_likelihood(z, x), model.observation.log_likelihood(z, x), rtol=0, atol=0)
    w = torch.softmax(torch.randn(3, 4, generator=gen(22), dtype=F64), -1)
    torch.testing.assert_close(model.estimate(x, w), (w.float().unsqueeze(-1) * x).sum(-2))
    td = {"radar": z, "observation": -z}
    assert model.measurement(td) is z and model.control(td) is None and model.output(z) is z


# ---- resampling --------------------------------------------------------------------------------
def ancestors_from_ends(ends) -> list[int]:
    """Slot i goes to the first particle j whose cumulative count ends[j] exceeds i."""
    n = len(ends)
    return [next(j for j in range(n) if ends[j] > i) for i in range(n)]


WEIGHTS = torch.tensor([[0.1, 0.0, 0.5, 0.2, 0.2, 1.0],   # unnormalised rows, with a zero weight
                        [3.0, 1.0, 0.0, 0.0, 2.0, 0.5],
                        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],   # no weight at all: uniform
                        [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]], dtype=F64)


def cdf_rows(w):
    """Each row's CDF scaled to N (uniform where the row has no weight), in float64."""
    n = w.shape[-1]
    out = []
    for row in w.tolist():
        total = sum(row)
        if not total > 0 or total == math.inf:
            row, total = [1.0] * n, float(n)
        acc, c = 0.0, []
        for x in row:
            acc += x
            c.append(n * acc / total)
        out.append(c)
    return out


def test_systematic_by_hand():
    from torchpf import resampling

    n = WEIGHTS.shape[-1]
    u = torch.rand(4, 1, generator=gen(30), dtype=F64)
    got = resampling.systematic_from_weights(WEIGHTS, gen(30))
    for row, c in enumerate(cdf_rows(WEIGHTS)):
        v = (1.0 - float(u[row])) * (1.0 - 2.0**-53)
        ends = [int(math.floor(x + v)) for x in c[:-1]] + [n]
        assert got[row].tolist() == ancestors_from_ends(ends), row
    assert got.dtype == torch.int64 and got[3].tolist() == list(range(n)) and 1 not in got[0].tolist()
    same = resampling.systematic(WEIGHTS[:2].log().float(), gen(30))
    assert torch.equal(same, got[:2])


def test_stratified_by_hand():
    from torchpf import resampling

    n = WEIGHTS.shape[-1]
    u = torch.rand(4, n, generator=gen(31), dtype=F64)
    got = resampling.stratified_from_weights(WEIGHTS, gen(31))
    for row, c in enumerate(cdf_rows(WEIGHTS)):
        points = [(i + float(u[row, i])) for i in range(n)]  # one point per stratum, scaled to N
        ends = [sum(p < x for p in points) for x in c[:-1]] + [n]
        assert got[row].tolist() == ancestors_from_ends(ends), row
    assert torch.equal(resampling.stratified(WEIGHTS[:2].log(), gen(31)), got[:2])


def test_multinomial_and_residual_by_hand():
    from torchpf import resampling

    n = WEIGHTS.shape[-1]
    flat = torch.where(WEIGHTS.sum(-1, keepdim=True) > 0, WEIGHTS, torch.ones_like(WEIGHTS))
    want = torch.multinomial(flat, n, replacement=True, generator=gen(32))
    assert torch.equal(resampling.multinomial_from_weights(WEIGHTS, gen(32)), want)
    assert torch.equal(resampling.multinomial(WEIGHTS[:2].log(), gen(32)), want[:2])
    batched = WEIGHTS.reshape(2, 2, n)
    assert torch.equal(resampling.multinomial_from_weights(batched, gen(32)), want.reshape(2, 2, n))
    # residual: floor(N w) copies in order, then multinomial draws on the remainders N w - floor(N w)
    nw = flat * (n / flat.sum(-1, keepdim=True))
    rem = nw - nw.floor()
    rem = torch.where(rem.sum(-1, keepdim=True) > 0, rem, torch.ones_like(rem))  # nothing left: uniform
    rest = torch.multinomial(rem, n, replacement=True, generator=gen(33))
    got = resampling.residual_from_weights(WEIGHTS, gen(33))
    for row in range(4):
        det = [j for j in range(n) for _ in range(int(nw[row, j].floor()))]
        assert got[row].tolist() == det + rest[row, len(det):].tolist(), row
    assert got[3].tolist() == list(range(n))
    assert torch.equal(resampling.residual(WEIGHTS[:2].log(), gen(33)), got[:2])


@pytest.mark.parametrize("scheme", ["systematic", "stratified", "multinomial", "residual"])
def test_rows_without_a_finite_positive_total_resample_uniformly(scheme):
    from torchpf import resampling

    bad = torch.tensor([[0.0, 0.0, 0.0, 0.0], [math.inf, 1.0, 1.0, 1.0], [math.nan, 1.0, 1.0, 1.0]], dtype=F64)
    got = resampling.get_from_weights(scheme)(bad, gen(34))
    ones = resampling.get_from_weights(scheme)(torch.ones(3, 4, dtype=F64), gen(34))
    assert torch.equal(got, ones)


def test_normalise_linear_weights_and_ess_by_hand():
    from torchpf import resampling

    lw = torch.tensor([[0.0, math.log(3.0), -math.inf], [-math.inf] * 3, [-200.0, -1000.0, -200.0]], dtype=F64)
    want = torch.tensor([[math.log(0.25), math.log(0.75), -math.inf], [-math.log(3.0)] * 3,
                         [-math.log(2.0), -800.0 - math.log(2.0), -math.log(2.0)]], dtype=F64)
    torch.testing.assert_close(resampling.normalise(lw), want, rtol=0, atol=1e-7)  # -log 3 taken in float32
    torch.testing.assert_close(resampling.normalise(lw[:1]), want[:1], rtol=0, atol=1e-12)  # no bad row
    w = resampling.linear_weights(want)
    torch.testing.assert_close(w, torch.tensor([[0.25, 0.75, math.exp(-80.0)], [1 / 3] * 3,
                                                [0.5, math.exp(-80.0), 0.5]], dtype=F64), rtol=1e-12, atol=0)
    assert resampling.LOG_WEIGHT_FLOOR == -80.0
    raw = torch.tensor([[1.0, 3.0, 0.0], [2.0, 2.0, 2.0]], dtype=F64)
    torch.testing.assert_close(resampling.ess_from_weights(raw), torch.tensor([16 / 10, 3.0], dtype=F64), rtol=0,
                               atol=1e-12)
    torch.testing.assert_close(resampling.effective_sample_size(lw), torch.tensor([1 / (1 / 16 + 9 / 16), 3.0, 2.0],
                                                                                  dtype=F64), rtol=1e-12, atol=0)


def test_unknown_schemes_are_named():
    from torchpf import resampling

    for bad in ("nope", ["systematic"], None):
        msg = f"unknown resampling scheme {bad!r}; expected one of ('systematic', 'stratified', 'multinomial', " \
              "'residual')"
        with pytest.raises(ValueError, match=re.escape(msg)):
            resampling.get(bad)
        with pytest.raises(ValueError, match=re.escape(msg)):
            resampling.get_from_weights(bad)
    for name in resampling.SCHEMES:
        assert resampling.get(name) is getattr(resampling, name)
        assert resampling.get_from_weights(name) is getattr(resampling, f"{name}_from_weights")


# ---- the particle filter ------------------------------------------------------------------------
def walk_model(learnable=False) -> StateSpaceModel:
    return in_float64(lambda: StateSpaceModel(GaussianPrior(torch.zeros(2), 0.5), LinearGaussianDynamics(2, 0.2),
                                              LinearGaussianObservation(2, 0.3, learnable=learnable)))


@pytest.mark.parametrize("kwargs, msg", [
    ({"num_particles": 0}, "num_particles must be a positive int, got 0"),
    ({"num_particles": True}, "num_particles must be a positive int, got True"),
    ({"num_particles": 2.0}, "num_particles must be a positive int, got 2.0"),
    ({"ess_threshold": True}, "ess_threshold must be in [0, 1], got True"),
    ({"ess_threshold": "0.5"}, "ess_threshold must be in [0, 1], got '0.5'"),
    ({"ess_threshold": -1e-9}, "ess_threshold must be in [0, 1], got -1e-09"),
    ({"ess_threshold": 1.0000001}, "ess_threshold must be in [0, 1], got 1.0000001"),
    ({"gradient": "reinforce"}, "gradient must be one of (None, 'stop_gradient', 'soft'), got 'reinforce'"),
    ({"soft_alpha": 0.0}, "soft_alpha must be in (0, 1], got 0.0"),
    ({"soft_alpha": 1.5}, "soft_alpha must be in (0, 1], got 1.5"),
    ({"soft_alpha": "1"}, "soft_alpha must be in (0, 1], got '1'"),
    ({"collapse_log_likelihood": math.inf}, "collapse_log_likelihood must be a float < inf or None, got inf"),
    ({"collapse_log_likelihood": math.nan}, "collapse_log_likelihood must be a float < inf or None, got nan"),
    ({"collapse_log_likelihood": "low"}, "collapse_log_likelihood must be a float < inf or None, got 'low'"),
    ({"resampling": "bogus"}, "unknown resampling scheme 'bogus'"),
])
def test_particle_filter_arguments_are_checked_by_name(kwargs, msg):
    from torchpf import ParticleFilter

    with pytest.raises(ValueError, match=re.escape(msg)):
        ParticleFilter(walk_model(), **kwargs)


def test_particle_filter_keeps_its_settings():
    from torchpf import ParticleFilter

    pf = ParticleFilter(walk_model(), 7, "residual", ess_threshold=1, gradient="soft", soft_alpha=1,
                        collapse_log_likelihood=-5)
    assert (pf.num_particles, pf.resampling, pf.ess_threshold, pf.gradient, pf.soft_alpha, pf.compile) == \
        (7, "residual", 1.0, "soft", 1.0, False)
    assert type(pf.ess_threshold) is float and type(pf.soft_alpha) is float
    assert pf._collapse_floor(torch.float32) == -5.0
    for edge in (0, 0.0, 1.0):
        assert ParticleFilter(walk_model(), ess_threshold=edge).ess_threshold == float(edge)
    default = ParticleFilter(walk_model())
    assert (default.num_particles, default.resampling, default.ess_threshold, default.gradient, default.soft_alpha) \
        == (500, "systematic", 0.5, None, 0.5)
    assert default._collapse_floor(torch.float32) == math.log(torch.finfo(torch.float64).tiny)
    assert ParticleFilter(walk_model(), collapse_log_likelihood=-math.inf)._collapse_floor(F64) == -math.inf


def test_init_and_a_step_without_resampling_by_hand():
    """ESS threshold 0: no resampling; the step is propagate, then lw + log p(z | s) normalised, and the evidence
    grows by the log of the normaliser."""
    from torchpf import ParticleFilter, resampling

    model = walk_model()
    pf = ParticleFilter(model, 16, ess_threshold=0.0)
    z0, z1 = torch.tensor([[0.1, -0.2], [1.0, 0.5]], dtype=F64), torch.tensor([[0.2, 0.0], [0.9, 0.7]], dtype=F64)
    state = pf.init((2,), observation=z0, generator=gen(40))
    x0 = model.sample_prior((2,), 16, gen(40))
    ll0 = model.log_likelihood(z0, x0)
    torch.testing.assert_close(state.particles, x0, rtol=0, atol=0)
    torch.testing.assert_close(state.log_weights, ll0 - ll0.logsumexp(-1, keepdim=True), rtol=0, atol=1e-12)
    torch.testing.assert_close(state.log_evidence, ll0.logsumexp(-1) - math.log(16), rtol=0, atol=1e-12)
    torch.testing.assert_close(state.weights, state.log_weights.exp(), rtol=0, atol=1e-15)
    torch.testing.assert_close(state.ess, resampling.effective_sample_size(state.log_weights), rtol=1e-12, atol=0)
    after = pf.step(state, z1, generator=gen(41))
    x1 = model.propagate(x0, None, gen(41))
    joint = state.log_weights + model.log_likelihood(z1, x1)
    torch.testing.assert_close(after.particles, x1, rtol=0, atol=0)
    torch.testing.assert_close(after.log_weights, joint - joint.logsumexp(-1, keepdim=True), rtol=0, atol=1e-12)
    torch.testing.assert_close(after.log_evidence, state.log_evidence + joint.logsumexp(-1), rtol=0, atol=1e-12)
    assert after.collapses.tolist() == [0, 0]
    fresh = pf.init((2,), generator=gen(40))
    assert torch.equal(fresh.log_weights, torch.full((2, 16), -math.log(16), dtype=F64))
    assert fresh.log_evidence.tolist() == [0.0, 0.0] and fresh.collapses.dtype == torch.long
    assert fresh.ess.tolist() == pytest.approx([16.0, 16.0], rel=1e-12)


@pytest.mark.parametrize("scheme", ["systematic", "residual"])
def test_a_step_that_resamples_every_row_by_hand(scheme):
    """Threshold 1: every row below N resamples (the scheme's draws first, then the process noise); the new
    weights are the likelihoods alone and the evidence grows by log mean exp of them."""
    from torchpf import ParticleFilter, resampling

    model = walk_model()
    pf = ParticleFilter(model, 16, scheme, ess_threshold=1.0)
    z0, z1 = torch.tensor([[0.1, -0.2], [1.0, 0.5]], dtype=F64), torch.tensor([[0.2, 0.0], [0.9, 0.7]], dtype=F64)
    state = pf.init((2,), observation=z0, generator=gen(42))
    after = pf.step(state, z1, generator=gen(43))
    g = gen(43)
    anc = resampling.get_from_weights(scheme)(state.weights, g)
    picked = torch.stack([state.particles[r, anc[r]] for r in range(2)])
    x = model.propagate(picked.transpose(-1, -2).contiguous().transpose(-1, -2), None, g)  # the filter's layout
    ll = model.log_likelihood(z1, x)
    torch.testing.assert_close(after.particles, x, rtol=0, atol=0)
    torch.testing.assert_close(after.log_weights, ll - ll.logsumexp(-1, keepdim=True), rtol=0, atol=1e-12)
    torch.testing.assert_close(after.log_evidence, state.log_evidence + ll.logsumexp(-1) - math.log(16), rtol=0,
                               atol=1e-12)


def test_a_predict_only_step_keeps_weights_and_evidence():
    from torchpf import ParticleFilter

    model = walk_model()
    pf = ParticleFilter(model, 16, ess_threshold=0.0)
    state = pf.init((2,), observation=torch.tensor([[0.1, -0.2], [1.0, 0.5]], dtype=F64), generator=gen(44))
    after = pf.step(state, None, generator=gen(45))
    torch.testing.assert_close(after.particles, model.propagate(state.particles, None, gen(45)), rtol=0, atol=0)
    for field in ("log_weights", "log_evidence", "collapses", "weights", "ess"):
        assert torch.equal(getattr(after, field), getattr(state, field)), field


def test_collapse_floor_decides_which_rows_are_skipped():
    """A reading 3 sigma (0.9) from every particle: log-likelihood about -4.5 - 2 log(0.3 sqrt(2 pi)); with the
    floor at -5 that row collapses (keeps its weights and evidence), the near row does not."""
    from torchpf import ParticleFilter

    model = in_float64(lambda: StateSpaceModel(GaussianPrior(torch.zeros(2), 1e-6), LinearGaussianDynamics(2, 1e-6),
                                               LinearGaussianObservation(2, 0.3)))
    z = torch.tensor([[0.0, 0.0], [0.9 / math.sqrt(2), 0.9 / math.sqrt(2)]], dtype=F64)
    ll_far = -0.5 * 9 - 2 * math.log(0.3) - math.log(2 * math.pi)
    for floor, collapsed in ((ll_far - 0.01, [0, 0]), (ll_far + 0.01, [0, 1])):
        for grad in (False, True):
            pf = ParticleFilter(model, 8, ess_threshold=0.0, collapse_log_likelihood=floor)
            state = pf.init((2,), generator=gen(46))
            with torch.set_grad_enabled(grad):
                lw = state.log_weights.clone().requires_grad_(grad)
                after = pf.update(state._replace(log_weights=lw), z)
            assert after.collapses.tolist() == collapsed, (floor, grad)
            if collapsed[1]:
                assert torch.equal(after.log_weights[1].detach(), state.log_weights[1])
                assert after.log_evidence[1].item() == 0.0
            else:
                assert after.log_evidence[1].item() == pytest.approx(ll_far, abs=1e-4)


def test_weights_estimate_and_ess_of_a_constructed_state():
    from torchpf import FilterState, ParticleFilter

    pf = ParticleFilter(walk_model(), 4)
    particles = torch.tensor([[[0.0, 0.0], [2.0, 0.0], [0.0, 4.0], [2.0, 4.0]]], dtype=F64)
    w = torch.tensor([[0.1, 0.2, 0.3, 0.4]], dtype=F64)
    state = FilterState(particles, w.log(), torch.zeros(1, dtype=F64), torch.zeros(1, dtype=torch.long))
    assert state.weights is None and state.ess is None  # derived on demand
    torch.testing.assert_close(pf.weights(state), w, rtol=1e-12, atol=0)
    torch.testing.assert_close(pf.estimate(state), torch.tensor([[1.2, 2.8]], dtype=F64), rtol=1e-12, atol=0)
    torch.testing.assert_close(pf.ess(state), 1 / (w**2).sum(-1), rtol=1e-12, atol=0)
    unnormalised = state._replace(log_weights=w.log() + 3.0)  # the estimate normalises
    torch.testing.assert_close(pf.estimate(unnormalised), torch.tensor([[1.2, 2.8]], dtype=F64), rtol=1e-12, atol=0)
    lw = w.log().requires_grad_(True)
    est = pf.estimate(state._replace(log_weights=lw))  # the differentiable path
    torch.testing.assert_close(est.detach(), torch.tensor([[1.2, 2.8]], dtype=F64), rtol=1e-12, atol=0)
    est[0, 0].backward()
    torch.testing.assert_close(lw.grad, w * (particles[..., 0] - 1.2), rtol=1e-12, atol=1e-15)
    tiny = state._replace(log_weights=torch.tensor([[0.0, -100.0, -1e4, -math.inf]], dtype=F64))
    torch.testing.assert_close(pf.weights(tiny), torch.tensor([[1.0] + [math.exp(-80.0)] * 3], dtype=F64),
                               rtol=1e-12, atol=0)


def test_a_model_with_its_own_estimate_is_asked_for_it():
    from torchpf import FilterState, ParticleFilter

    class MaxWeight(StateSpaceModel):
        def estimate(self, particles, weights):
            self.seen = weights
            best = weights.argmax(-1)[..., None, None].expand(*particles.shape[:-2], 1, 2)
            return particles.gather(-2, best)[..., 0, :]

    model = MaxWeight(GaussianPrior(torch.zeros(2), 0.5), LinearGaussianDynamics(2, 0.2),
                      LinearGaussianObservation(2, 0.3))
    pf = ParticleFilter(model, 3)
    particles = torch.tensor([[[0.0, 1.0], [5.0, 6.0], [2.0, 3.0]]])
    state = FilterState(particles, torch.tensor([[0.0, 1.0, 0.5]]), torch.zeros(1), torch.zeros(1, dtype=torch.long))
    assert pf.estimate(state).tolist() == [[5.0, 6.0]]
    e = torch.tensor([1.0, math.e, math.exp(0.5)])
    torch.testing.assert_close(model.seen, (e / e.sum())[None])  # normalised weights


def test_reset_checks_its_mask_and_returns_the_same_state_for_no_rows():
    from torchpf import ParticleFilter

    pf = ParticleFilter(walk_model(), 8)
    state = pf.init((2, 3), generator=gen(47))
    assert pf.reset(state, torch.zeros(2, 3, dtype=torch.bool)) is state
    msg = "reset mask must have shape (2, 3) (or that many entries), got (5,)"
    with pytest.raises(ValueError, match=re.escape(msg)):
        pf.reset(state, torch.zeros(5, dtype=torch.bool))
    z = torch.randn(2, 3, 2, generator=gen(48), dtype=F64)
    mask = [True, False, False, False, True, False]  # a flat list of the 6 entries
    fresh = pf.reset(state, mask, observation=z, generator=gen(49))
    want = pf.init((2,), observation=z.reshape(6, 2)[[0, 4]], generator=gen(49))
    for field in ("particles", "log_weights", "log_evidence", "collapses", "weights", "ess"):
        got = getattr(fresh, field).reshape(6, *getattr(fresh, field).shape[2:])
        old = getattr(state, field).reshape(6, *getattr(state, field).shape[2:])
        assert torch.equal(got[[0, 4]], getattr(want, field)), field
        assert torch.equal(got[[1, 2, 3, 5]], old[[1, 2, 3, 5]]), field


def test_observation_and_prior_shapes_are_checked_by_name():
    from torchpf import ParticleFilter

    pf = ParticleFilter(walk_model(), 8)
    state = pf.init((4,), generator=gen(50))
    msg = "observation shape (3, 2) does not match the filter's batch shape (4,) (log-weights (4, 8))"
    with pytest.raises(ValueError, match=re.escape(msg)):
        pf.update(state, torch.zeros(3, 2, dtype=F64))

    class Wrong(StateSpaceModel):
        def sample_prior(self, batch_shape, num_particles, generator=None, observation=None):
            return torch.zeros(*batch_shape, num_particles + 1, 2)

        def log_likelihood(self, observation, particles):
            return torch.zeros(particles.shape[:-2])

    bad = Wrong(GaussianPrior(torch.zeros(2), 0.5), LinearGaussianDynamics(2, 0.2), LinearGaussianObservation(2, 0.3))
    with pytest.raises(ValueError, match=re.escape("the prior returned particles of shape (4, 9, 2), expected "
                                                   "(4, 8, 'D')")):
        ParticleFilter(bad, 8).init((4,))
    with pytest.raises(ValueError, match=re.escape("log-likelihood has shape (4,), expected (4, 8)")):
        ParticleFilter(bad, 8).update(state, torch.zeros(4, 2))


def test_run_filters_a_sequence_with_controls():
    from torchpf import ParticleFilter

    model = walk_model()
    pf = ParticleFilter(model, 32)
    zs = torch.randn(4, 3, 2, generator=gen(51), dtype=F64)
    us = torch.randn(4, 3, 2, generator=gen(52), dtype=F64)
    est, final = pf.run(zs, us, generator=gen(53))
    g = gen(53)
    state = pf.init((3,), observation=zs[0], generator=g)
    want = [pf.estimate(state)]
    for t in range(1, 4):
        state = pf.step(state, zs[t], us[t], generator=g)
        want.append(pf.estimate(state))
    assert torch.equal(est, torch.stack(want)) and torch.equal(final.log_evidence, state.log_evidence)
    est2, _ = pf.run(zs.reshape(4, 3, 1, 2), batch_shape=(3, 1), generator=gen(53))
    assert est2.shape == (4, 3, 1, 2)
