"""Exact values for torchpf's pieces: the Kalman filter against the textbook equations computed by hand in
float64, the models' densities, Jacobians and shapes against their formulas, and the messages of their errors.
Written to kill the mutants the behaviour tests let through (``tests/mutate.sh torchpf.kalman`` and the other
modules; docs/MUTATION.md)."""

from __future__ import annotations

import math
import re

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from tests.labelled_generators import CudaLabelled
from torchpf import KalmanFilter, KalmanFilterTransform, ParticleFilterTransform
from torchpf.fit import OnlineNoiseFit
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
    kf = KalmanFilter(linear_model(), gate=None)  # the textbook filter takes every reading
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


# ---- fitting the noise ----------------------------------------------------------------------------
def fit_data(steps=4):
    """A short 1-row, 2-D track and its readings, with non-zero controls (float64)."""
    g = torch.Generator().manual_seed(3)
    obs = torch.randn(steps, 1, 2, generator=g, dtype=F64)
    controls = 0.3 * torch.randn(steps, 1, 2, generator=g, dtype=F64)
    return obs, controls


def test_fit_noise_ascends_the_stop_gradient_evidence_with_adam():
    """Each iteration's history entry is the stop-gradient filter's mean log-evidence per step (same scheme, N,
    controls and generator); Adam's first step moves the log-sigma by exactly lr uphill, the second as Adam
    does with the stop-gradient estimator's gradient."""
    from torchpf import ParticleFilter, fit_noise

    obs, controls = fit_data()
    model = walk_model(learnable=True)
    history = fit_noise(model, obs, controls, num_particles=16, iterations=2, lr=0.1, resampling="multinomial",
                        generator=torch.Generator().manual_seed(5))
    twin = walk_model(learnable=True)
    pf = ParticleFilter(twin, num_particles=16, resampling="multinomial", gradient="stop_gradient")
    opt = torch.optim.Adam(twin.parameters(), lr=0.1)
    g = torch.Generator().manual_seed(5)
    expected, first_log = [], None
    for _ in range(2):
        opt.zero_grad()
        _, state = pf.run(obs, controls, generator=g)
        objective = state.log_evidence.mean() / 4
        (-objective).backward()
        if first_log is None:
            uphill = -twin.observation.scale.log.grad.sign()  # the gradient of the evidence
        opt.step()
        if first_log is None:
            first_log = twin.observation.scale.log.detach().clone()
        expected.append(objective.item())
    assert history == expected
    assert pf.num_particles == 16 and (state.log_weights != -math.log(16)).any()
    torch.testing.assert_close(first_log, torch.tensor(math.log(0.3), dtype=F64) + 0.1 * uphill,
                               rtol=0, atol=1e-9)
    torch.testing.assert_close(model.observation.scale.log, twin.observation.scale.log, rtol=0, atol=0)


def test_fit_noise_gradient_is_the_stop_gradient_one():
    """With resampling on every step, the detached-weights gradient (gradient=None) differs from the
    stop-gradient one: the second iterate tells them apart."""
    from torchpf import ParticleFilter, fit_noise

    obs, controls = fit_data(6)
    model = walk_model(learnable=True)
    fit_noise(model, obs, controls, num_particles=8, iterations=3, lr=0.1, generator=torch.Generator().manual_seed(2))
    twin = walk_model(learnable=True)
    pf = ParticleFilter(twin, num_particles=8, gradient=None)
    opt = torch.optim.Adam(twin.parameters(), lr=0.1)
    g = torch.Generator().manual_seed(2)
    for _ in range(3):
        opt.zero_grad()
        (-pf.run(obs, controls, generator=g)[1].log_evidence.mean() / 6).backward()
        opt.step()
    assert not torch.allclose(model.observation.scale.log, twin.observation.scale.log, rtol=0, atol=1e-9)


def test_fit_noise_defaults_and_silence(capsys):
    from torchpf import fit_noise

    obs, _ = fit_data(2)
    model = walk_model(learnable=True)
    history = fit_noise(model, obs[:, 0], generator=torch.Generator().manual_seed(0))  # [T, Z]: no batch
    assert len(history) == 200 and capsys.readouterr().out == ""
    twin = walk_model(learnable=True)
    assert fit_noise(twin, obs[:, 0], num_particles=256, iterations=200, lr=0.05, resampling="systematic",
                     generator=torch.Generator().manual_seed(0), verbose=False) == history
    assert len(fit_noise(walk_model(learnable=True), obs, iterations=1)) == 1


@pytest.mark.parametrize("iterations, printed", [(12, range(12)), (20, [*range(0, 20, 2), 19])])
def test_fit_noise_verbose_prints_a_tenth_of_the_iterations_and_the_last(capsys, iterations, printed):
    from torchpf import fit_noise

    obs, _ = fit_data(2)
    history = fit_noise(walk_model(learnable=True), obs, num_particles=4, iterations=iterations, verbose=True,
                        generator=torch.Generator().manual_seed(0))
    lines = capsys.readouterr().out.splitlines()
    assert lines == [f"fit {it + 1}/{iterations}: log-evidence per step {history[it]:.4f}" for it in printed]


def test_fit_noise_errors_name_the_problem():
    from torchpf import fit_noise

    obs, _ = fit_data(2)
    with pytest.raises(ValueError, match="^model has no learnable parameter: build its noise scales with "
                                         "learnable=True$"):
        fit_noise(walk_model(), obs)

    class Huge(nn.Module):
        """A learnable sensor whose log-likelihood is a huge finite number: the evidence overflows to inf."""

        def __init__(self):
            super().__init__()
            self.p = nn.Parameter(torch.zeros((), dtype=F64))

        def log_likelihood(self, observation, particles):
            return torch.full(particles.shape[:-1], 1e308, dtype=F64) + self.p

    model = StateSpaceModel(walk_model().prior, walk_model().dynamics, Huge())
    with pytest.raises(ValueError, match=re.escape("log-evidence became inf at iteration 0: the data are impossible "
                                                   "under the current parameters (check units and the prior)")):
        fit_noise(model, obs, num_particles=4)


# ---- resampling: batch shapes, float32 weights, extreme draws ------------------------------------------
@pytest.mark.parametrize("scheme", ["systematic", "stratified", "multinomial", "residual"])
def test_a_batch_of_any_shape_resamples_each_row_as_the_flat_batch(scheme):
    """[2, 3, 4] weights with a row of no weight: each row resampled as in the flat [6, 4] batch (that row
    uniformly); the same for normalising log-weights with a row of all -inf."""
    from torchpf import resampling

    w = torch.tensor([[2.0, 0.0, 1.0, 1.0], [0.5, 3.0, 0.0, 1.0], [1.0, 1.0, 5.0, 0.0]], dtype=F64).repeat(2, 1)
    w[4] = 0.0
    f = resampling.get_from_weights(scheme)
    assert torch.equal(f(w.reshape(2, 3, 4), gen(40)), f(w, gen(40)).reshape(2, 3, 4))
    assert f(w, gen(40))[4].tolist() == f(torch.ones(1, 4, dtype=F64), gen(40)).tolist()[0] or scheme == "multinomial"
    lw = w.log()
    want = resampling.normalise(lw)
    torch.testing.assert_close(want[4], torch.full((4,), -math.log(4.0), dtype=F64), rtol=0, atol=1e-7)
    torch.testing.assert_close(resampling.normalise(lw.reshape(2, 3, 4)), want.reshape(2, 3, 4), rtol=0, atol=0)


@pytest.mark.parametrize("scheme", ["systematic", "stratified"])
def test_float32_weights_resample_as_their_exact_float64_values(scheme):
    """The CDF is summed in float64: 10^4 float32 weights a row give the counts of the same weights in float64
    (a float32 running sum drifts by ~1e-3 of a particle and moves some counts)."""
    from torchpf import resampling

    w = torch.rand(4, 10_000, generator=gen(41))
    f = resampling.get_from_weights(scheme)
    assert torch.equal(f(w, gen(42)), f(w.double(), gen(42)))


@pytest.mark.parametrize("u, want", [(0.0, [1, 1, 2]), (1.0 - 2.0**-53, [1, 2, 2])])
def test_zero_weight_particles_get_no_copy_at_the_extreme_draws(monkeypatch, u, want):
    """Weights (0, 1, 1), points (i + u) / 3: at either end of the uniform draw's range [0, 1) the zero-weight
    particle gets no copy (u = 0: points 0, 1/3, 2/3; u -> 1: points just below 1/3, 2/3, 1)."""
    from torchpf import resampling

    monkeypatch.setattr(resampling, "_uniform", lambda shape, device, generator: torch.full(shape, u, dtype=F64))
    w = torch.tensor([[0.0, 1.0, 1.0]], dtype=F64)
    assert resampling.systematic_from_weights(w).tolist() == [want]
    assert resampling.stratified_from_weights(w).tolist() == [want]


# ---- the Kalman filter: a model missing its pieces, a prior that reads the reading, dtypes ---------------
def test_check_model_names_every_piece_of_a_model_that_has_none():
    msg = ("the Kalman filter cannot run Module: it lacks prior.moments(), dynamics.jacobian(), dynamics.covariance(), "
           "observation.jacobian(), observation.covariance() (a Gaussian prior")
    with pytest.raises(ValueError, match=re.escape(msg)):
        check_model(nn.Module())


def test_kalman_init_hands_the_first_reading_to_the_prior():
    """A prior that centres on the first reading (as the car's does) gets it from init(observation=z)."""
    class AtReading(GaussianPrior):
        def moments(self, batch_shape, observation=None):
            mean, cov = super().moments(batch_shape)
            return (mean if observation is None else observation[..., :2].clone()), cov

    model = linear_model()
    model.prior = in_float64(lambda: AtReading(torch.tensor(PRIOR_MEAN), torch.tensor(PRIOR_SIGMA)))
    z = torch.tensor([[0.3, 0.5, -0.2]], dtype=F64)
    m, p, ll = hand_update(z[0, :2], diag(PRIOR_SIGMA), z[0])
    state = KalmanFilter(model).init((1,), observation=z)
    torch.testing.assert_close(state.mean[0], m, rtol=0, atol=1e-12)
    torch.testing.assert_close(state.log_evidence[0], ll, rtol=0, atol=1e-12)


def test_kalman_reads_a_float32_reading_in_its_own_dtype():
    """A float32 reading of a float64 filter is used as the float64 value it is: bit for bit the same result."""
    kf = KalmanFilter(linear_model())
    z = torch.tensor([[0.3, 0.5, -0.2], [1.0, -0.7, 0.1]])
    state = kf.init((2,))
    single, double = kf.update(state, z), kf.update(state, z.double())
    for a, b in zip(single, double):
        assert a.dtype == b.dtype and torch.equal(a, b)


def test_kalman_mismatch_message_names_a_two_dim_batch():
    kf = KalmanFilter(linear_model())
    with pytest.raises(ValueError, match=re.escape("observation shape (2, 4, 3) does not match the filter's batch "
                                                   "shape (2, 3)")):
        kf.update(kf.init((2, 3)), torch.zeros(2, 4, 3, dtype=F64))


# ---- the particle filter: reset without a reading, bad controls of every shape, soft alpha = 1, chunks -------
def test_reset_without_a_reading_draws_the_fresh_rows_from_the_prior():
    from torchpf import ParticleFilter

    pf = ParticleFilter(walk_model(), 8)
    state = pf.step(pf.init((3,), generator=gen(60)), torch.ones(3, 2, dtype=F64), generator=gen(61))
    fresh = pf.reset(state, torch.tensor([False, True, False]), generator=gen(62))
    want = pf.init((1,), generator=gen(62))
    for got, old, new in zip(fresh, state, want):
        assert torch.equal(got[1], new[0]) and torch.equal(got[[0, 2]], old[[0, 2]])


def walk_filter(batch, **kwargs):
    from torchpf import ParticleFilter

    pf = ParticleFilter(walk_model(), 8, ess_threshold=0.0, **kwargs)
    return pf, pf.init(batch, observation=torch.zeros(*batch, 2, dtype=F64), generator=gen(63))


@pytest.mark.parametrize("batch, control, failed", [
    ((2, 3), "per_row", [[False, False, False], [False, False, True]]),   # [2, 3, C]: one row's control
    ((2, 3), "per_env", [[True, True, True], [False, False, False]]),     # [2, C] for 2 envs of 3 filters
    ((3,), "shared_nan", [True, True, True]),                             # one [C] control for every row
    ((2,), "shared_nan", [True, True]),                                   # ... also when C happens to equal B
    ((3,), "broadcast", [True, True, True]),                              # a [1, C] control of no finite entry
])
def test_a_bad_control_fails_exactly_the_rows_it_reaches(batch, control, failed):
    """A NaN control fails the rows that read it: they keep their cloud and evidence and count a collapse."""
    pf, state = walk_filter(batch)
    u = {"per_row": torch.zeros(2, 3, 2, dtype=F64), "per_env": torch.zeros(2, 2, dtype=F64),
         "shared_nan": torch.tensor([math.nan, 0.1], dtype=F64),
         "broadcast": torch.tensor([[math.inf, math.nan]], dtype=F64)}[control]
    if control == "per_row":
        u[1, 2, 0] = math.nan
    elif control == "per_env":
        u[0, 1] = math.inf
    if control == "per_env":  # the model adds u to every filter of the env
        pf.model.dynamics.f = lambda s, c: s + c[:, None, None, :]
    after = pf.step(state, torch.zeros(*batch, 2, dtype=F64), u, generator=gen(64))
    failed = torch.tensor(failed)
    assert torch.equal(after.collapses, failed.long())
    assert torch.equal(after.particles[failed], state.particles[failed])
    assert torch.equal(after.log_evidence[failed], state.log_evidence[failed])
    assert not torch.equal(after.particles[~failed], state.particles[~failed]) or not (~failed).any()


def test_a_nan_scalar_control_fails_every_row():
    from torchpf import ParticleFilter

    model = in_float64(lambda: StateSpaceModel(GaussianPrior(torch.zeros(2), 0.5),
                                               AdditiveGaussianDynamics(lambda s, u: s + u, 2, 0.2),
                                               LinearGaussianObservation(2, 0.3)))
    pf = ParticleFilter(model, 8)
    state = pf.init((2,), generator=gen(65))
    after = pf.step(state, torch.zeros(2, 2, dtype=F64), torch.tensor(math.nan, dtype=F64), generator=gen(66))
    assert after.collapses.tolist() == [1, 1] and torch.equal(after.particles, state.particles)
    ok = pf.step(state, torch.zeros(2, 2, dtype=F64), torch.tensor(0.5, dtype=F64), generator=gen(66))
    assert ok.collapses.tolist() == [0, 0]


def test_update_weights_a_state_of_any_weights():
    """update() of non-uniform weights: lw + log p(z | s), normalised (not the likelihoods alone)."""
    pf, state = walk_filter((2,))
    z = torch.tensor([[0.3, -0.1], [0.0, 0.2]], dtype=F64)
    after = pf.update(state, z)
    joint = state.log_weights + pf.model.log_likelihood(z, state.particles)
    torch.testing.assert_close(after.log_weights, joint - joint.logsumexp(-1, keepdim=True), rtol=0, atol=1e-12)
    torch.testing.assert_close(after.log_evidence, state.log_evidence + joint.logsumexp(-1), rtol=0, atol=1e-12)


def test_maybe_resample_draws_from_the_generator_given():
    from torchpf import ParticleFilter

    pf = ParticleFilter(walk_model(), 16, ess_threshold=1.0)
    state = pf.init((2,), observation=torch.tensor([[0.4, 0.0], [0.0, -0.4]], dtype=F64), generator=gen(67))
    torch.manual_seed(1)
    a = pf.maybe_resample(state, gen(68))
    torch.manual_seed(2)
    b = pf.maybe_resample(state, gen(68))
    assert torch.equal(a.particles, b.particles) and not torch.equal(a.particles, state.particles)


def test_soft_resampling_with_alpha_one_draws_from_the_weights_and_is_uniform_after():
    """alpha = 1: q = w, so the draws follow the weights (all on the one particle holding the weight) and the
    reweighting w / q leaves uniform weights."""
    from torchpf import FilterState, ParticleFilter

    pf = ParticleFilter(walk_model(), 4, ess_threshold=1.0, gradient="soft", soft_alpha=1.0)
    particles = torch.arange(8, dtype=F64).reshape(1, 4, 2)
    lw = torch.tensor([[-1e-9, -40.0, -40.0, -40.0]], dtype=F64)
    state = FilterState(particles, lw, torch.zeros(1, dtype=F64), torch.zeros(1, dtype=torch.long))
    after = pf.maybe_resample(state, gen(69))
    assert torch.equal(after.particles, particles[:, :1].expand(1, 4, 2))
    torch.testing.assert_close(after.log_weights, torch.full((1, 4), -math.log(4), dtype=F64), rtol=0, atol=1e-12)


def test_soft_resampling_of_a_two_dim_batch_equals_the_flat_batch():
    from torchpf import ParticleFilter

    pf = ParticleFilter(walk_model(), 8, ess_threshold=1.0, gradient="soft", soft_alpha=0.5)
    z = torch.randn(6, 2, generator=gen(70), dtype=F64)
    flat = pf.init((6,), observation=z, generator=gen(71))
    grid = type(flat)(*(t.reshape(2, 3, *t.shape[1:]) for t in flat))
    a, b = pf.maybe_resample(flat, gen(72)), pf.maybe_resample(grid, gen(72))
    for x, y in zip(a, b):
        assert torch.equal(x, y.reshape(x.shape))


class _Duck:
    """A model by its methods alone: no ``batch_shape`` attribute, not an ``nn.Module``."""

    def __init__(self):
        self.inner = walk_model()

    def sample_prior(self, *args, **kwargs):
        return self.inner.sample_prior(*args, **kwargs)

    def propagate(self, *args, **kwargs):
        return self.inner.propagate(*args, **kwargs)

    def log_likelihood(self, *args):
        return self.inner.log_likelihood(*args)

    def estimate(self, *args):
        return self.inner.estimate(*args)


@pytest.mark.parametrize("case", ["per_filter_gain", "no_batch_shape", "two_dim_env_batch"])
def test_chunked_steps_equal_one_chunk_for_every_model_and_batch(monkeypatch, case):
    """Chunks are cut along the env rows only: a model whose filters per env differ (a sensor gain per filter,
    batch_shape (3,)), a model with no batch_shape, and a 2-D env batch all step as in one chunk."""
    import torchpf.filter as filter_module
    from torchpf import ParticleFilter

    n = 4
    if case == "per_filter_gain":
        gain = torch.tensor([1.0, 2.0, 3.0], dtype=F64)[:, None, None]
        base = walk_model()
        model = StateSpaceModel(base.prior, base.dynamics, in_float64(lambda: GaussianObservation(
            lambda s: s * gain, 2, 0.3)), batch_shape=(3,))
        batch = (20, 3)
    else:
        model, batch = (_Duck(), (40,)) if case == "no_batch_shape" else (walk_model(), (4, 10))
    pf = ParticleFilter(model, n)
    z = torch.randn(3, *batch, 2, generator=gen(73), dtype=F64)

    def run(chunk_particles):
        monkeypatch.setattr(filter_module, "CHUNK_PARTICLES", chunk_particles)
        g = gen(74)
        state = pf.init(batch, observation=z[0], generator=g)
        for t in (1, 2):
            state = pf.step(state, z[t], generator=g)
        return state

    one, chunked = run(10**9), run(16 * n * (3 if case == "per_filter_gain" else 1))
    for a, b in zip(one, chunked):
        assert torch.equal(a, b)


# ---- the models: stub messages, an unbatched reading, a batched radar Jacobian -----------------------------
def test_the_jacobian_stubs_say_what_the_kalman_filter_needs():
    dyn = AdditiveGaussianDynamics(lambda s, u: s, 2, 0.1)
    with pytest.raises(NotImplementedError, match=re.escape(
            "AdditiveGaussianDynamics has no Jacobian: the Kalman filter needs LinearGaussianDynamics or a dynamics "
            "class that implements jacobian(mean, control) -> [*B, D, D]")):
        dyn.jacobian(torch.zeros(2), None)
    with pytest.raises(NotImplementedError, match=re.escape(
            "GaussianObservation has no Jacobian: the (extended) Kalman filter needs jacobian(states) -> [*B, Z, D]")):
        GaussianObservation(lambda s: s, 2, 0.1).jacobian(torch.zeros(2))


def test_a_reading_with_no_batch_dims_is_weighted():
    obs = in_float64(lambda: GaussianObservation(lambda s: 2.0 * s, 2, torch.tensor([0.5, 0.25])))
    z, particles = torch.tensor([1.0, -1.0], dtype=F64), torch.tensor([[0.5, -0.5], [0.0, 0.0]], dtype=F64)
    want = [-2 * math.log(2 * math.pi) / 2 - math.log(0.125),
            -0.5 * (4.0 + 16.0) - math.log(2 * math.pi) - math.log(0.125)]
    torch.testing.assert_close(obs.log_likelihood(z, particles), torch.tensor(want, dtype=F64), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match=re.escape("observation must have last dim 2, got shape (3,)")):
        obs.log_likelihood(torch.zeros(3, dtype=F64), particles)


def test_range_bearing_jacobian_of_a_two_dim_batch_of_four_dim_states():
    obs = in_float64(lambda: RangeBearingObservation(0.1, 0.1, site=(1.0, -1.0)))
    states = torch.randn(2, 3, 4, generator=gen(75), dtype=F64)
    jac = obs.jacobian(states)
    assert jac.shape == (2, 3, 2, 4) and torch.equal(jac[..., 2:], torch.zeros(2, 3, 2, 2, dtype=F64))
    torch.testing.assert_close(jac, obs.jacobian(states.reshape(6, 4)).reshape(2, 3, 2, 4), rtol=0, atol=0)


def test_particle_filter_init_hands_the_first_reading_to_the_prior():
    from torchpf import ParticleFilter

    class AtReading(GaussianPrior):
        def sample(self, shape, generator=None, observation=None):
            x = super().sample(shape, generator)
            return x if observation is None else x + observation[..., None, :]

    model = walk_model()
    model.prior = in_float64(lambda: AtReading(torch.zeros(2), 0.5))
    z = torch.tensor([[5.0, -5.0]], dtype=F64)
    state = ParticleFilter(model, 8).init((1,), observation=z, generator=gen(76))
    torch.testing.assert_close(state.particles, model.prior.sample((1, 8), gen(76)) + z[:, None], rtol=0, atol=0)


def a_state(lw):
    from torchpf import FilterState

    lw = torch.tensor(lw, dtype=F64)
    particles = torch.randn(*lw.shape, 2, generator=gen(77), dtype=F64)
    return FilterState(particles, lw, torch.zeros(lw.shape[:-1], dtype=F64), torch.zeros(lw.shape[:-1],
                                                                                        dtype=torch.long))


def test_a_row_exactly_at_the_ess_threshold_is_kept_and_its_weights_carried_into_the_step():
    """ESS = 2 = 0.5 N exactly (weights 1/2, 1/2, 0, 0): not below the threshold, so not resampled; the step then
    weights the kept, non-uniform weights by the likelihood."""
    from torchpf import ParticleFilter

    pf = ParticleFilter(walk_model(), 4, ess_threshold=0.5)
    state = a_state([[-math.log(2), -math.log(2), -math.inf, -math.inf], [-0.1, -1.0, -2.0, -3.0]])
    assert pf.ess(state)[0].item() == 2.0
    kept = pf.maybe_resample(state, gen(78))
    assert kept is state
    z = torch.tensor([[0.1, 0.2], [-0.3, 0.0]], dtype=F64)
    after = pf.step(state, z, generator=gen(79))
    x = pf.model.propagate(state.particles, None, gen(79))
    joint = state.log_weights + pf.model.log_likelihood(z, x)
    torch.testing.assert_close(after.log_weights, joint - joint.logsumexp(-1, keepdim=True), rtol=0, atol=1e-12)


def test_the_collapse_floor_holds_after_every_row_was_resampled():
    """Every row resampled (the likelihood-only path): a reading whose best particle's log-likelihood is 0.01 below
    the floor collapses the row; 0.01 above, it does not."""
    from torchpf import ParticleFilter

    model = walk_model()
    z0, z1 = torch.tensor([[0.2, 0.1]], dtype=F64), torch.tensor([[2.0, -2.0]], dtype=F64)

    def step(floor):
        pf = ParticleFilter(model, 16, ess_threshold=1.0, collapse_log_likelihood=floor)
        state = pf.init((1,), observation=z0, generator=gen(80))
        assert pf.ess(state).item() < 16
        return pf.step(state, z1, generator=gen(81))

    best = model.log_likelihood(z1, step(-math.inf).particles).max().item()
    assert step(best + 0.01).collapses.tolist() == [1]
    assert step(best - 0.01).collapses.tolist() == [0]


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_a_nan_or_inf_likelihood_makes_that_particle_impossible_not_the_row(bad):
    from torchpf import ParticleFilter

    class OneBad(LinearGaussianObservation):
        def log_likelihood(self, observation, particles):
            ll = super().log_likelihood(observation, particles).clone()
            ll[..., 0] = bad
            return ll

    base = walk_model()
    model = StateSpaceModel(base.prior, base.dynamics, in_float64(lambda: OneBad(2, 0.3)))
    pf = ParticleFilter(model, 4, ess_threshold=0.0)
    state = a_state([[-math.log(4)] * 4])
    z = torch.tensor([[0.1, 0.0]], dtype=F64)
    after = pf.update(state, z)
    ll = base.log_likelihood(z, state.particles)[0, 1:] - math.log(4)
    assert after.collapses.tolist() == [0] and after.log_weights[0, 0].item() == -math.inf
    torch.testing.assert_close(after.log_weights[0, 1:], ll - ll.logsumexp(-1), rtol=0, atol=1e-12)
    torch.testing.assert_close(after.log_evidence[0], ll.logsumexp(-1), rtol=0, atol=1e-12)


@pytest.mark.parametrize("rows_per_chunk", [16, 32])
def test_chunks_of_any_multiple_of_16_rows_draw_the_noise_of_one_draw(monkeypatch, rows_per_chunk):
    """5 particles of 2 dims (10 numbers a row, not a multiple of 16), 40 rows in chunks, with a control shared by
    every row (not chunked with the rows): bit for bit the state of one chunk."""
    import torchpf.filter as filter_module
    from torchpf import ParticleFilter

    pf = ParticleFilter(walk_model(), 5)
    z = torch.randn(3, 40, 2, generator=gen(82), dtype=F64)
    u = torch.tensor([0.1, -0.2], dtype=F64)

    def run(chunk_particles, control):
        monkeypatch.setattr(filter_module, "CHUNK_PARTICLES", chunk_particles)
        g = gen(83)
        state = pf.init((40,), observation=z[0], generator=g)
        for t in (1, 2):
            state = pf.step(state, z[t], control, generator=g)
        return state

    for control in (None, u):
        one, chunked = run(10**9, control), run(rows_per_chunk * 5, control)
        assert all(torch.equal(a, b) for a, b in zip(one, chunked)), control


def test_one_particle_is_accepted():
    from torchpf import ParticleFilter

    state = ParticleFilter(walk_model(), 1).init((2,), observation=torch.zeros(2, 2, dtype=F64), generator=gen(84))
    assert state.particles.shape == (2, 1, 2) and state.log_weights.tolist() == [[0.0], [0.0]]


def two_rows(layout_particle_last):
    """Row 0 needs resampling (ESS ~ 1), row 1 does not (non-uniform weights, ESS 2.18 of 4)."""
    lw = torch.log_softmax(torch.tensor([[0.0, -8.0, -8.0, -8.0], [-0.1, -1.0, -2.0, -3.0]], dtype=F64), -1)
    state = a_state(lw.tolist())
    if layout_particle_last:
        state = state._replace(particles=state.particles.transpose(-1, -2).contiguous().transpose(-1, -2))
    return state


def test_a_row_kept_beside_a_resampled_row_carries_its_weights_into_the_step():
    """Particles in the plain [B, N, D] layout (not particle-last): the kept row's weights still weight the
    likelihood."""
    from torchpf import ParticleFilter

    pf = ParticleFilter(walk_model(), 4, ess_threshold=0.5)
    state = two_rows(False)
    z = torch.tensor([[0.1, 0.2], [-0.3, 0.0]], dtype=F64)
    after = pf.step(state, z, generator=gen(85))
    joint = state.log_weights[1] + pf.model.log_likelihood(z[1:], after.particles[1:])[0]
    torch.testing.assert_close(after.log_weights[1], joint - joint.logsumexp(-1), rtol=0, atol=1e-12)
    ll0 = pf.model.log_likelihood(z[:1], after.particles[:1])[0]
    torch.testing.assert_close(after.log_weights[0], ll0 - ll0.logsumexp(-1), rtol=0, atol=1e-12)


@pytest.mark.parametrize("particle_last", [False, True])
def test_soft_resampling_weights_stay_w_over_q_and_enter_the_step(particle_last):
    """Soft resampling of one row of two: its new weights are w[a] / q[a] normalised (not uniform), the other row
    is kept; the step then adds the likelihood to those weights."""
    from torchpf import ParticleFilter

    pf = ParticleFilter(walk_model(), 4, ess_threshold=0.5, gradient="soft", soft_alpha=0.5)
    state = two_rows(particle_last)
    resampled = pf.maybe_resample(state, gen(86))
    assert torch.equal(resampled.log_weights[1], state.log_weights[1])
    a = [int((state.particles[0] == p).all(-1).nonzero()) for p in resampled.particles[0]]
    lw0 = state.log_weights[0]
    log_q = torch.logaddexp(lw0 + math.log(0.5), torch.tensor(math.log(0.5 / 4), dtype=F64))
    want = lw0[a] - log_q[a]
    torch.testing.assert_close(resampled.log_weights[0], want - want.logsumexp(-1), rtol=0, atol=1e-12)
    assert not torch.allclose(resampled.log_weights[0], torch.full((4,), -math.log(4), dtype=F64))
    every = ParticleFilter(walk_model(), 4, ess_threshold=1.0, gradient="soft", soft_alpha=0.5)
    z = torch.tensor([[0.1, 0.2], [-0.3, 0.0]], dtype=F64)
    before = every.maybe_resample(state, gen(87))
    after = every.step(state, z, generator=gen(87))
    joint = before.log_weights + every.model.log_likelihood(z, after.particles)
    torch.testing.assert_close(after.log_weights, joint - joint.logsumexp(-1, keepdim=True), rtol=0, atol=1e-12)


def test_noise_is_drawn_in_the_model_dtype_and_the_particle_layout():
    """A float64 sensor's noise is float64 noise; a 2-D particle-last cloud (no batch) gets its noise in that
    layout, as the prior draws its cloud."""
    from torchpf.models import particle_layout, randn_like_layout

    obs = in_float64(lambda: GaussianObservation(lambda s: s, 2, 0.5))
    states = torch.tensor([[1.0, 2.0], [3.0, 4.0]], dtype=F64)
    torch.testing.assert_close(obs.sample(states, gen(88)), states + 0.5 * torch.randn(2, 2, generator=gen(88),
                                                                                         dtype=F64), rtol=0, atol=0)
    cloud = particle_layout((5, 2), torch.zeros((), dtype=F64), gen(89))
    noise = randn_like_layout(cloud, gen(90))
    assert noise.transpose(-1, -2).is_contiguous()
    assert torch.equal(noise, particle_layout((5, 2), cloud, gen(90)))
    prior = in_float64(lambda: GaussianPrior(torch.tensor([1.0, -1.0]), 0.5))
    drawn = prior.sample((5,), gen(91))
    assert drawn.transpose(-1, -2).is_contiguous()
    assert torch.equal(drawn, prior.mean + 0.5 * particle_layout((5, 2), prior.mean, gen(91)))


def test_range_bearing_learnable_flag_and_an_unbatched_reading():
    assert list(RangeBearingObservation(0.1, 0.2).parameters()) == []
    learnable = RangeBearingObservation(0.1, 0.2, learnable=True)
    assert [p.shape for p in learnable.parameters()] == [torch.Size([2])]
    obs = in_float64(lambda: RangeBearingObservation(0.5, 0.25, site=(1.0, 1.0)))
    z = torch.tensor([2.0, 0.0], dtype=F64)
    particles = torch.tensor([[3.0, 1.0], [1.0, 2.0]], dtype=F64)  # range 2 bearing 0; range 1 bearing pi/2
    const = -math.log(0.125) - math.log(2 * math.pi)
    want = [const, const - 0.5 * ((1.0 / 0.5) ** 2 + (math.pi / 2 / 0.25) ** 2)]
    torch.testing.assert_close(obs.log_likelihood(z, particles), torch.tensor(want, dtype=F64), rtol=0, atol=1e-12)


def test_pieces_are_built_in_the_default_dtype_and_read_the_observation_key():
    """Matrices and sites given as float64 tensors are stored in the default dtype (float32 here), so a float32
    cloud runs through them; a model reads ``"observation"`` unless told otherwise."""
    from tensordict import TensorDict

    h = torch.tensor([[1.0, 0.0], [1.0, 1.0]], dtype=F64)
    lin = LinearGaussianObservation(2, 0.1, matrix=h)
    radar = RangeBearingObservation(0.1, 0.1, site=torch.tensor([1.0, 1.0], dtype=F64))
    assert lin.matrix.dtype == torch.float32 and radar.site.dtype == torch.float32
    cloud = torch.zeros(3, 2)
    assert lin.log_likelihood(torch.zeros(2), cloud).dtype == torch.float32
    model = StateSpaceModel(GaussianPrior(torch.zeros(2), 1.0), LinearGaussianDynamics(2, 0.1), lin)
    td = TensorDict({"observation": torch.ones(4, 2), "radar": torch.zeros(4, 2)}, batch_size=[4])
    assert model.observation_key == "observation" and torch.equal(model.measurement(td), torch.ones(4, 2))


def test_scales_are_fixed_unless_learnable_and_named_in_their_errors():
    pieces = {"dynamics": lambda **k: AdditiveGaussianDynamics(lambda s, u: s, 1, 0.1, **k),
              "linear dynamics": lambda **k: LinearGaussianDynamics(1, 0.1, **k),
              "sensor": lambda **k: GaussianObservation(lambda s: s, 1, 0.1, **k)}
    for name, build in pieces.items():
        assert list(build().parameters()) == [], name
        assert len(list(build(learnable=True).parameters())) == 1, name
    with pytest.raises(ValueError, match=re.escape("observation sigma must be finite and > 0, got -1.0")):
        GaussianObservation(lambda s: s, 1, -1.0)
    a, b = torch.tensor([[0.5]], dtype=F64), torch.tensor([[2.0, 1.0]], dtype=F64)
    dyn = LinearGaussianDynamics(1, torch.tensor(0.1, dtype=F64), transition=a, control_matrix=b)
    assert (dyn.transition.dtype, dyn.control_matrix.dtype, dyn.scale.log.dtype) == (torch.float32,) * 3
    out = dyn.sample(torch.ones(2, 1), torch.ones(2), gen(92))
    assert out.dtype == torch.float32 and out.shape == (2, 1)


def test_the_prior_is_built_in_the_default_dtype_learnable_on_request_and_named_in_its_error():
    from torchpf.models import particle_layout

    prior = GaussianPrior(torch.zeros(2, dtype=F64), 0.5)
    assert prior.mean.dtype == torch.float32 and list(prior.parameters()) == []
    assert len(list(GaussianPrior(torch.zeros(2), 0.5, learnable=True).parameters())) == 1
    with pytest.raises(ValueError, match=re.escape("prior sigma must be finite and > 0, got 0.0")):
        GaussianPrior(torch.zeros(2), 0.0)
    empty = particle_layout((3, 4, 2), torch.zeros((), dtype=F64), noise=False)
    assert empty.dtype == F64 and empty.shape == (3, 4, 2) and empty.transpose(-1, -2).is_contiguous()


# ---- the transforms: partial-reset rows, saved state, messages, repr --------------------------------------
# A 2-D state seen through the identity with sigma 0.3, prior N([1, -1], 0.5^2 I): a Kalman filter's first
# update is then, per coordinate, m = m0 + g (z - m0), var = P R / (P + R) with g = P / (P + R).
P0, R0 = 0.25, 0.09
M0 = torch.tensor([1.0, -1.0])


def transform_model(batch_shape=(), learnable=False) -> StateSpaceModel:
    return StateSpaceModel(GaussianPrior(M0.tolist(), 0.5), LinearGaussianDynamics(2, 0.1),
                           LinearGaussianObservation(2, 0.3, learnable=learnable), batch_shape=batch_shape)


def mask_reset(transform, mask, observation):
    """The transform's reset hook as TorchRL's ``maybe_reset`` calls it: the ``_reset`` mask without the state."""
    batch = observation.shape[:1]
    return transform._reset(TensorDict({"_reset": mask.reshape(-1, 1)}, batch_size=batch),
                            TensorDict({"observation": observation}, batch_size=batch))


def test_a_mask_only_partial_reset_of_several_filters_per_env_takes_each_env_own_readings():
    z = torch.randn(4, 3, 2, generator=gen(80))  # 4 envs x 3 filters each
    mask = torch.tensor([False, True, False, True])  # 2 reset envs: neither 1 nor the 3 filters per env
    out = mask_reset(KalmanFilterTransform(transform_model((3,))), mask, z)
    g = P0 / (P0 + R0)
    torch.testing.assert_close(out["kf", "_mean"][mask], M0 + g * (z[mask] - M0), rtol=0, atol=1e-6)
    torch.testing.assert_close(out["kf", "_cov"][mask], torch.eye(2).expand(2, 3, 2, 2) * P0 * R0 / (P0 + R0),
                               rtol=0, atol=1e-7)
    evidence = torch.distributions.Normal(M0, math.sqrt(P0 + R0)).log_prob(z[mask]).sum(-1)
    torch.testing.assert_close(out["kf", "log_evidence"][mask], evidence, rtol=0, atol=1e-5)
    torch.testing.assert_close(out["observation"][mask], out["kf", "_mean"][mask], rtol=0, atol=0)
    assert torch.equal(out["measurement"], z)
    for key in (("kf", "_mean"), ("kf", "_cov"), ("kf", "log_evidence"), "observation"):
        assert not out[key][~mask].any(), key  # the zero placeholders TorchRL's merge replaces


def test_a_mask_only_partial_reset_writes_the_estimate_in_the_reading_dtype():
    z = torch.tensor([[0.4, -0.2], [9.0, 9.0], [1.0, 2.0]], dtype=F64)  # a float64 reading, a float32 model
    mask = torch.tensor([True, False, True])
    out = mask_reset(KalmanFilterTransform(transform_model()), mask, z)
    assert out["observation"].dtype == F64 and out["measurement"].dtype == F64
    g = P0 / (P0 + R0)
    torch.testing.assert_close(out["observation"][mask], (M0 + g * (z[mask].float() - M0)).double(),
                               rtol=0, atol=1e-6)
    assert out["observation"][1].tolist() == [0.0, 0.0]


def test_a_mask_only_partial_reset_with_fit_noise_writes_the_noise_scales():
    pf = ParticleFilterTransform(transform_model(learnable=True), 16, seed=0, fit_noise=OnlineNoiseFit())
    out = mask_reset(pf, torch.tensor([True, False]), torch.zeros(2, 2))
    torch.testing.assert_close(out["pf", "noise_scales"], torch.full((2, 1), 0.3), rtol=0, atol=1e-7)


def test_a_missing_key_message_names_the_transform_the_key_and_the_leaf_keys_present():
    td = TensorDict({"position": torch.zeros(2, 2), "sensor": {"range": torch.zeros(2, 1)}}, batch_size=[2])
    with pytest.raises(ValueError, match=re.escape(
            "KalmanFilterTransform: the model's observation_key 'observation' is not in the env's output "
            "(keys: ['position', ('sensor', 'range')])")):
        KalmanFilterTransform(transform_model())._reset(None, td)
    radar = StateSpaceModel(GaussianPrior(M0.tolist(), 0.5), LinearGaussianDynamics(2, 0.1),
                            LinearGaussianObservation(2, 0.3), observation_key="radar")
    td = TensorDict({"radar": torch.zeros(2, 2), "sensor": {"range": torch.zeros(2, 1)}}, batch_size=[2])
    with pytest.raises(ValueError, match=re.escape(
            "ParticleFilterTransform: out_key 'observation' is not in the env's output (keys: ['radar', "
            "('sensor', 'range'), ('pf', '_particles'), ('pf', '_log_weights'), ('pf', 'log_evidence'), "
            "('pf', 'collapses'), ('pf', 'ess')])")):  # the state is written before the estimate
        ParticleFilterTransform(radar, 8)._reset(None, td)


@pytest.mark.parametrize("cls", [ParticleFilterTransform, KalmanFilterTransform])
def test_calling_a_filter_transform_outside_an_env_says_where_it_belongs(cls):
    td = TensorDict({"observation": torch.zeros(2, 2)}, batch_size=[2])
    with pytest.raises(NotImplementedError, match=re.escape(
            f"{cls.__name__} filters inside an env (it needs the env's step order); append it to a TransformedEnv")):
        cls(transform_model())(td)


def test_the_extra_state_of_an_unseeded_transform_round_trips_and_unseeds():
    unseeded = ParticleFilterTransform(num_particles=8)
    assert unseeded.get_extra_state() == {"seed": None, "generator": None, "device": None}
    seeded = ParticleFilterTransform(num_particles=8, seed=4)
    seeded.load_state_dict(unseeded.state_dict())
    assert seeded.generator is None and repr(seeded).endswith("seed=None)")


def test_the_extra_state_of_a_seeded_transform_holds_seed_generator_and_device_and_round_trips():
    seeded = ParticleFilterTransform(num_particles=8, seed=5)
    extra = seeded.get_extra_state()
    assert extra["seed"] == 5 and extra["device"] == "cpu"
    assert torch.equal(extra["generator"], torch.Generator().manual_seed(5).get_state())
    fresh = ParticleFilterTransform(num_particles=8)
    fresh.load_state_dict(seeded.state_dict())
    assert repr(fresh).endswith("seed=5)") and fresh.generator.device == torch.device("cpu")
    assert torch.equal(fresh.generator.get_state(), extra["generator"])


def test_the_repr_shows_a_gradient_estimator_and_fit_noise_when_given():
    assert repr(ParticleFilterTransform(num_particles=8, gradient="stop_gradient")) == (
        "ParticleFilterTransform(in_keys=[], out_keys=['observation'], num_particles=8, resampling='systematic', "
        "ess_threshold=0.5, gradient='stop_gradient', measurement_key='measurement', prefix='pf', seed=None)")
    fitted = ParticleFilterTransform(num_particles=8, fit_noise=OnlineNoiseFit(every=3))
    assert repr(fitted) == (
        "ParticleFilterTransform(in_keys=[], out_keys=['observation'], num_particles=8, resampling='systematic', "
        "ess_threshold=0.5, fit_noise=OnlineNoiseFit(every=3, lr=0.02, betas=(0.9, 0.999)), "
        "measurement_key='measurement', prefix='pf', seed=None)")
    assert repr(fitted.clone()) == repr(fitted)


def test_a_kalman_transform_keeps_its_out_key_and_seed():
    kf = KalmanFilterTransform(out_key="estimate", seed=3)
    assert repr(kf) == ("KalmanFilterTransform(in_keys=[], out_keys=['estimate'], measurement_key='measurement', "
                        "prefix='kf', seed=3)")
    assert torch.equal(kf.generator.get_state(), torch.Generator().manual_seed(3).get_state())


def test_a_generator_is_on_a_device_only_of_the_same_type():
    from torchpf.transforms import _same_device

    cpu = torch.Generator()
    assert _same_device(cpu, torch.device("cpu"))
    assert not _same_device(cpu, torch.device("cuda")) and not _same_device(cpu, torch.device("cuda", 0))


def test_zeros_for_the_partial_reset_rows_take_the_particle_last_layout_of_their_values():
    from torchpf.transforms import _zeros_like_layout

    for like in (torch.ones(2, 3, 5).transpose(-1, -2), torch.ones(3, 5).t()):  # [.., N, D] over [.., D, N]
        out = _zeros_like_layout(like, (4, *like.shape[1:]))
        assert out.shape == (4, *like.shape[1:]) and not out.any()
        assert not out.is_contiguous() and out.transpose(-1, -2).is_contiguous()
    for like, shape in ((torch.ones(3, 4), (6, 4)), (torch.ones(3), (5,))):  # row-major, and one dim
        out = _zeros_like_layout(like, shape)
        assert out.shape == shape and out.is_contiguous() and not out.any()


# -- torchpf.transforms: the model found through batched and transformed envs ------------------------------
def test_the_model_of_a_batched_env_is_the_first_workers_built_with_its_own_kwargs():
    import functools

    from torchrl.envs import SerialEnv, StepCounter, TransformedEnv

    from envs.grid import GridNavEnv
    from torchpf.transforms import find_state_space_model

    def sigma(env):
        return float(find_state_space_model(TransformedEnv(env, StepCounter())).observation.scale())

    cart = functools.partial(GridNavEnv, obs_model="cartesian")
    assert sigma(SerialEnv(2, [functools.partial(cart, obs_sigma=0.3), functools.partial(cart, obs_sigma=0.6)])) \
        == pytest.approx(0.3)
    assert sigma(SerialEnv(2, cart, create_env_kwargs=[{"obs_sigma": 0.4}, {"obs_sigma": 0.6}])) == pytest.approx(0.4)
    assert sigma(SerialEnv(2, cart, create_env_kwargs={"obs_sigma": 0.5})) == pytest.approx(0.5)


def test_no_model_to_find_names_the_env_given():
    from torchrl.envs import PendulumEnv, StepCounter, TransformedEnv

    from torchpf.transforms import find_state_space_model

    with pytest.raises(ValueError, match=r"^cannot find a state-space model on TransformedEnv: it has no "
                                         r"state_space_model\(\) method; "
                                         r"pass model= \(a torchpf.models.StateSpaceModel\)$"):
        find_state_space_model(TransformedEnv(PendulumEnv(), StepCounter()))


def _nested_radar_env(out_key="observation"):
    """The grid env with its radar reading moved to the nested key ("sensors", "radar"), filtered from there."""
    from torchrl.envs import Compose, RenameTransform, TransformedEnv

    from envs.grid import GridNavEnv

    model = GridNavEnv().state_space_model()
    model.observation_key = ("sensors", "radar")
    return TransformedEnv(GridNavEnv(batch_size=[3]), Compose(
        RenameTransform(["radar"], [("sensors", "radar")], create_copy=False),
        ParticleFilterTransform(model=model, num_particles=16, seed=0, out_key=out_key)))


def test_a_nested_reading_key_is_found_in_the_spec_and_a_sub_spec_is_no_out_key():
    env = _nested_radar_env()
    td = env.rollout(3)
    assert td["next", "observation"].shape == (3, 3, 2) and ("sensors", "radar") in td["next"].keys(True, True)
    with pytest.raises(ValueError, match=r"^ParticleFilterTransform: out_key 'sensors' is not in the env's "
                                         r"observation spec \(keys: \[.*\('sensors', 'radar'\)\]\)$"):
        _ = _nested_radar_env(out_key="sensors").observation_spec


def test_a_reading_key_missing_from_the_spec_names_the_transform_the_role_and_the_key():
    from torchrl.envs import TransformedEnv

    from envs.grid import GridNavEnv

    model = GridNavEnv().state_space_model()
    model.observation_key = ("sensors", "radar")
    env = TransformedEnv(GridNavEnv(batch_size=[3]), ParticleFilterTransform(model=model, num_particles=16))
    with pytest.raises(ValueError, match=r"^ParticleFilterTransform: the model's observation_key \('sensors', "
                                         r"'radar'\) is not in the env's observation spec \(keys: \["):
        _ = env.observation_spec


def test_a_step_without_the_filter_state_says_to_reset_first():
    from torchrl.envs import TransformedEnv

    from envs.grid import GridNavEnv

    env = TransformedEnv(GridNavEnv(batch_size=[3]), ParticleFilterTransform(num_particles=16))
    td = env.reset().exclude("pf").set("action", torch.zeros(3, dtype=torch.long))
    with pytest.raises(KeyError, match=r"^'ParticleFilterTransform: no filter state in the tensordict passed to "
                                       r"step\(\); call env.reset\(\) first and pass its output on'$"):
        env.step(td)


def test_a_transform_given_its_model_knows_it_before_it_is_attached():
    from envs.car import CarEnv

    t = ParticleFilterTransform(model=CarEnv().state_space_model())
    assert t.num_particles == 30 and t.in_keys == ["observation"]  # the model's own count and key
    assert ParticleFilterTransform().num_particles is None and ParticleFilterTransform().in_keys == []


def test_the_estimate_takes_the_reading_dtype_on_reset_and_step():
    from torchrl.envs import TransformedEnv

    from envs.grid import GridNavEnv

    model = GridNavEnv().state_space_model().double()  # a float64 filter on float32 readings
    env = TransformedEnv(GridNavEnv(batch_size=[3]), ParticleFilterTransform(model=model, num_particles=16, seed=0))
    td = env.rollout(3)
    assert td["observation"].dtype == torch.float32 and td["next", "observation"].dtype == torch.float32


@pytest.mark.parametrize("kwargs, message", [
    ({"gradient": "bogus"}, "gradient"),
    ({"ess_threshold": 2.0}, "ess_threshold"),
    ({"collapse_log_likelihood": math.inf}, "collapse_log_likelihood must be a float < inf or None, got inf"),
])
def test_a_transform_refuses_bad_filter_settings_when_built_not_at_the_first_reset(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ParticleFilterTransform(num_particles=16, **kwargs)


def test_the_transforms_filter_settings_reach_its_filter():
    from torchrl.envs import TransformedEnv

    from envs.grid import GridNavEnv

    t = ParticleFilterTransform(num_particles=16, resampling="multinomial", ess_threshold=0.25,
                                gradient="stop_gradient", collapse_log_likelihood=-math.inf)
    TransformedEnv(GridNavEnv(batch_size=[2]), t).reset()
    f = t.filter
    assert (f.resampling, f.ess_threshold, f.gradient, f.collapse_log_likelihood) == (
        "multinomial", 0.25, "stop_gradient", -math.inf)


def test_a_filter_transforms_default_keys():
    t = ParticleFilterTransform()
    assert (t.out_key, t.measurement_key, t.prefix, t.out_keys) == ("observation", "measurement", "pf", ["observation"])
    k = KalmanFilterTransform()
    assert (k.out_key, k.measurement_key, k.prefix, k.out_keys) == ("observation", "measurement", "kf", ["observation"])
    assert t._seed is None and k._seed is None and t.generator is None and k.generator is None


@pytest.mark.parametrize("kwargs, message", [
    ({"out_key": ""}, "out_key must be a tensordict key (a str or a tuple of str), got ''"),
    ({"out_key": ("obs", 3)}, "out_key must be a tensordict key (a str or a tuple of str), got ('obs', 3)"),
    ({"measurement_key": ("raw", "")}, "measurement_key must be a tensordict key (a str or a tuple of str), "
                                       "got ('raw', '')"),
    ({"measurement_key": ()}, "measurement_key must be a tensordict key (a str or a tuple of str), got ()"),
    ({"prefix": ""}, "prefix must be a non-empty str not starting with '_', got ''"),
    ({"model": 3}, "model must be a torchpf.models.StateSpaceModel (an nn.Module), got int"),
    ({"seed": "x"}, "seed must be an int or None, got 'x'"),
])
def test_bad_transform_arguments_are_named_with_their_value(kwargs, message):
    with pytest.raises(ValueError, match="^" + re.escape(message) + "$"):
        ParticleFilterTransform(**kwargs)


def test_a_transform_with_no_model_and_no_env_says_how_to_give_it_one():
    with pytest.raises(ValueError, match=r"^ParticleFilterTransform has no model: append it to an env with "
                                         r"state_space_model\(\), or pass model=$"):
        _ = ParticleFilterTransform().model


def _normalised_grid(inner, outer=None):
    from torchrl.envs import TransformedEnv

    from envs.grid import GridNavEnv

    env = TransformedEnv(GridNavEnv(batch_size=[2]), inner)
    return TransformedEnv(env, outer, auto_unwrap=False) if outer is not None else env


def _harness_is_a_library(monkeypatch):
    """A mutation tester's trampolines stand between the library's own frames: count them as library frames, so
    the warning's line is the test's under the mutation run too."""
    import importlib.util

    import torchpf.transforms

    spec = importlib.util.find_spec("mutmut")
    if spec is not None and spec.submodule_search_locations:
        monkeypatch.setattr(torchpf.transforms, "_LIBRARIES",
                            torchpf.transforms._LIBRARIES + tuple(spec.submodule_search_locations))


def test_a_normaliser_before_the_filter_warns_once_with_the_whole_message_at_the_callers_line(monkeypatch):
    import inspect
    import warnings

    from torchrl.envs import Compose, ObservationNorm, UnsqueezeTransform

    _harness_is_a_library(monkeypatch)
    norm = ObservationNorm(loc=0.0, scale=1.0, in_keys=["radar"])
    env = _normalised_grid(norm, ParticleFilterTransform(num_particles=8))  # the normaliser one env further in
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        line = inspect.currentframe().f_lineno + 1
        _ = env.transform.model
    [w] = [w for w in caught if "precedes" in str(w.message)]
    assert w.category is UserWarning and (w.filename, w.lineno) == (__file__, line)  # this line, not a library's
    env = _normalised_grid(norm.clone(), ParticleFilterTransform(num_particles=8))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        line = inspect.currentframe().f_lineno + 1
        env.reset()
    [deep] = [w for w in caught if "precedes" in str(w.message)]  # met inside TorchRL's reset, frames deep
    assert (deep.filename, deep.lineno) == (__file__, line)
    assert str(w.message) == ("ObservationNorm precedes ParticleFilterTransform on ['radar']: the filter takes "
                              "normalised values for raw readings (its likelihood and estimate are then wrong); "
                              "place the normalising transform after the filter")
    quiet = [  # a transform that is not a normaliser, and a normaliser writing another key, leave the reading raw
        _normalised_grid(Compose(UnsqueezeTransform(-1, in_keys=["radar"], out_keys=["radar_1"]),
                                 ParticleFilterTransform(num_particles=8))),
        _normalised_grid(Compose(ObservationNorm(loc=0.0, scale=1.0, in_keys=["radar"], out_keys=["radar_n"]),
                                 ParticleFilterTransform(num_particles=8)))]
    for env in quiet:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            _ = env.transform[-1].model
        assert not [w for w in caught if "precedes" in str(w.message)]


def test_the_warning_names_str_and_nested_keys_together():
    import warnings

    from torchrl.envs import Compose, ObservationNorm, RenameTransform

    model = __import__("envs.grid", fromlist=["GridNavEnv"]).GridNavEnv().state_space_model()
    model.observation_key = ("sensors", "radar")
    env = _normalised_grid(Compose(
        RenameTransform(["radar"], [("sensors", "radar")], create_copy=False),
        ObservationNorm(loc=0.0, scale=1.0, in_keys=[("sensors", "radar"), "observation"]),
        ParticleFilterTransform(model=model, num_particles=8)))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _ = env.transform[-1].model
    [w] = [w for w in caught if "precedes" in str(w.message)]
    assert "on [('sensors', 'radar'), 'observation']:" in str(w.message)


def test_a_partial_reset_given_the_state_draws_from_the_filters_generator_and_weights_by_the_readings():
    """Per-radar filters (5 per car): the reset cars get fresh clouds drawn from the transform's own generator
    (torch's global seed does not matter) and weighted by their first readings; the other cars keep theirs."""
    from torchrl.envs import TransformedEnv

    from envs.car import CarEnv

    env = TransformedEnv(CarEnv(batch_size=[4], distance_noise=25.0, seed=0), ParticleFilterTransform(seed=3))
    td = env.reset()
    td = env.step(td.set("action", torch.zeros(4, dtype=torch.long)))["next"]
    mask = torch.tensor([False, True, False, True])

    def reset(global_seed):
        torch.manual_seed(global_seed)
        env.base_env.set_seed(7)  # the same readings
        env.transform.set_seed(3)
        return env.reset(td.clone().set("_reset", mask.unsqueeze(-1)))

    a, b = reset(0), reset(1)
    assert torch.equal(a["pf", "_particles"], b["pf", "_particles"])
    assert torch.equal(a["pf", "_particles"][~mask], td["pf", "_particles"][~mask])
    fresh = a["pf", "_log_weights"][mask]  # [2, 5, N]: weighted by the reading, so not uniform
    assert fresh.shape[:2] == (2, 5) and (fresh.amax(-1) - fresh.amin(-1) > 1e-3).all()


def test_the_state_spec_keeps_the_envs_state_and_adds_the_filters_but_no_outputs():
    from torchrl.envs import TransformedEnv

    from envs.grid import GridNavEnv

    env = TransformedEnv(GridNavEnv(batch_size=[3]), ParticleFilterTransform(num_particles=16))
    state = env.full_state_spec
    shapes = {k: (tuple(state[k].shape), state[k].dtype) for k in state.keys(True, True)}
    assert shapes == {
        "true_state": ((3, 2), torch.float32), "target_index": ((3,), torch.int64),
        "idle_steps": ((3, 1), torch.int64), "episode_steps": ((3, 1), torch.int64),
        ("pf", "_particles"): ((3, 16, 2), torch.float32), ("pf", "_log_weights"): ((3, 16), torch.float32),
        ("pf", "log_evidence"): ((3, 1), torch.float32), ("pf", "collapses"): ((3, 1), torch.int64)}
    assert env.full_observation_spec[("pf", "ess")].shape == (3, 1)  # a diagnostic: an output, not state
    assert set(env.input_spec.keys()) == {"full_state_spec", "full_action_spec"}  # nothing else in the input spec


def test_a_generator_is_on_a_device_of_the_same_index_or_of_any_index_when_none_is_asked():
    from torchpf.transforms import _same_device

    assert _same_device(CudaLabelled(0), torch.device("cuda"))  # "cuda": any index
    assert _same_device(CudaLabelled(0), torch.device("cuda", 0))
    assert not _same_device(CudaLabelled(0), torch.device("cuda", 1))
    assert not _same_device(CudaLabelled(1), torch.device("cuda", 0))


def test_a_mask_only_partial_reset_of_several_filters_per_env_draws_each_blocks_rows_from_its_generator():
    from torchpf import BlockGenerators

    def fresh(mask, generator, z):
        pf = ParticleFilterTransform(transform_model((3,)), num_particles=8)
        pf.generator = generator
        return mask_reset(pf, mask, z)["pf", "_particles"][mask]

    z = torch.randn(6, 3, 2, generator=gen(81))  # 6 envs x 3 filters: blocks of 4 and 2 envs
    mask = torch.tensor([False, True, False, True, True, False])
    together = fresh(mask, BlockGenerators([gen(1), gen(2)], [4, 2]), z)
    alone = torch.cat([fresh(mask[:4], gen(1), z[:4]), fresh(mask[4:], gen(2), z[4:])])
    assert together.shape == (3, 3, 8, 2) and torch.equal(together, alone)


def test_an_input_spec_without_a_state_spec_gets_one_holding_the_filter_state():
    from torchrl.data import Composite
    from torchrl.envs import TransformedEnv

    from envs.grid import GridNavEnv

    env = TransformedEnv(GridNavEnv(batch_size=[3]), ParticleFilterTransform(num_particles=10))
    spec = env.base_env.input_spec.clone()
    spec["full_state_spec"] = None
    out = env.transform.transform_input_spec(spec)["full_state_spec"]
    assert isinstance(out, Composite) and out.shape == (3,)
    assert set(out.keys(True, True)) == {("pf", "_particles"), ("pf", "_log_weights"), ("pf", "log_evidence"),
                                         ("pf", "collapses")}


def test_a_model_that_reads_its_key_its_own_way_gets_the_missing_key_message_too():
    from envs.car import CarEnv

    model = CarEnv(batch_size=[2]).state_space_model()  # its measurement() reshapes the reading it gets
    td = TensorDict({"radar": torch.zeros(2, 5)}, batch_size=[2])
    with pytest.raises(ValueError, match=re.escape("ParticleFilterTransform: the model's observation_key "
                                                   "'observation' is not in the env's output (keys: ['radar'])")):
        ParticleFilterTransform(model, 8)._reset(None, td)


def test_a_generator_on_another_device_is_replaced_by_one_of_the_same_seed_and_blocks_are_refused():
    from torchpf import BlockGenerators

    pf = ParticleFilterTransform(transform_model(), 8, seed=5)
    pf.generator = CudaLabelled(0)  # as if the transform had run on a GPU and now reads CPU readings
    gen = pf._generator(torch.device("cpu"))
    assert gen is pf.generator and type(gen) is torch.Generator and gen.device == torch.device("cpu")
    assert gen.initial_seed() == 5
    pf.generator = BlockGenerators([CudaLabelled(0), CudaLabelled(0)], [2, 2])
    with pytest.raises(ValueError, match=re.escape("the filter's BlockGenerators are on cuda:0, its readings on "
                                                   "cpu: give it generators on the readings' device")):
        pf._generator(torch.device("cpu"))


def test_a_given_model_that_cannot_be_filtered_says_so_when_asked_for_the_in_keys():
    model = transform_model()
    model.num_particles = 0  # the model's own particle count, used when the transform is given none
    with pytest.raises(ValueError, match="^num_particles must be a positive int, got 0$"):
        _ = ParticleFilterTransform(model).in_keys  # not [] as for a transform with no model yet
    assert ParticleFilterTransform().in_keys == []
