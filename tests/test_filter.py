"""The batched particle filter (torchpf.filter; issue 2, "What the tests must prove").

The oracle is the Kalman filter on the 2-D linear-Gaussian random walk of ``conftest.py``
(process 0.07, Cartesian observation 0.05). Every draw uses a seeded ``torch.Generator``.
"""

from __future__ import annotations

import math

import pytest
import torch
from conftest import simulate_radar_track

from torchpf import KalmanFilter, ParticleFilter
from torchpf.models import (
    RangeBearingObservation,
    wrap_angle,
)


def _gen(seed):
    return torch.Generator().manual_seed(seed)


# ---------------------------------------------------------------------------------------------
# Kalman oracle
# ---------------------------------------------------------------------------------------------
def test_pf_mean_approaches_kalman_mean_at_root_n_rate(random_walk, simulate):
    model = random_walk()
    _, obs = simulate(30, 64, _gen(0))
    km, kstate = KalmanFilter(model).run(obs)
    kf_sd = torch.diagonal(kstate.cov, dim1=-2, dim2=-1).sqrt().mean()
    errors = {}
    with torch.no_grad():
        for n in (100, 400, 1600):
            pm, _ = ParticleFilter(model, num_particles=n).run(obs, generator=_gen(n))
            errors[n] = float(((pm - km) ** 2).mean().sqrt() / kf_sd)
    # 1/sqrt(N): each 4x more particles halves the error; N err^2 stays roughly constant
    assert 1.5 < errors[100] / errors[400] < 2.7, errors
    assert 1.5 < errors[400] / errors[1600] < 2.7, errors
    scaled = [n * e**2 for n, e in errors.items()]
    assert max(scaled) / min(scaled) < 2.0, errors
    assert errors[400] < 0.3


@pytest.mark.parametrize("scheme", ["systematic", "stratified", "multinomial", "residual"])
def test_pf_rmse_within_two_percent_of_kalman_at_500(random_walk, simulate, scheme):
    model = random_walk()
    states, obs = simulate(40, 256 if scheme == "systematic" else 96, _gen(1))
    km, _ = KalmanFilter(model).run(obs)
    with torch.no_grad():
        pm, state = ParticleFilter(model, num_particles=500, resampling=scheme).run(obs, generator=_gen(2))
    rmse = lambda m: float(((m - states) ** 2).sum(-1).mean().sqrt())  # noqa: E731
    assert abs(rmse(pm) / rmse(km) - 1) < 0.02, (rmse(pm), rmse(km))
    assert int(state.collapses.sum()) == 0


def test_evidence_is_unbiased_with_adaptive_resampling(random_walk, simulate):
    # E[Z_hat / Z] = 1: many independent filters on one observation sequence; Z from the Kalman filter.
    model = random_walk(dtype=torch.float64)
    _, obs = simulate(8, 1, _gen(3), dtype=torch.float64)
    reps = 4000
    obs = obs.expand(-1, reps, -1)
    log_z = KalmanFilter(model).run(obs[:, :1])[1].log_evidence
    pf = ParticleFilter(model, num_particles=32, ess_threshold=0.5)
    resampled = []
    with torch.no_grad():
        state = pf.init((reps,), observation=obs[0], generator=_gen(4))
        for t in range(1, obs.shape[0]):
            resampled.append(float((pf.ess(state) < 0.5 * 32).double().mean()))
            state = pf.step(state, obs[t], generator=_gen(100 + t))
    ratio = (state.log_evidence - log_z).exp()
    se = float(ratio.std() / math.sqrt(reps))
    assert abs(float(ratio.mean()) - 1.0) < 3 * se, (float(ratio.mean()), se)
    assert 0.05 < sum(resampled) / len(resampled) < 0.95  # adaptive: some steps resample, some not
    # log Z_hat itself is biased low (Jensen)
    assert float(state.log_evidence.mean()) < float(log_z)


# ---------------------------------------------------------------------------------------------
# Gradients
# ---------------------------------------------------------------------------------------------
def _grad_log_z(pf_or_kf, model, obs, generator=None):
    param = model.observation.scale.log
    param.grad = None
    _, state = pf_or_kf.run(obs, generator=generator)
    state.log_evidence.mean().backward()
    return float(param.grad)


def test_stop_gradient_estimator_approaches_kalman_gradient(random_walk, simulate):
    model = random_walk(obs_sigma=0.08, learnable_obs=True)  # gradient of log Z at a wrong sigma
    _, obs = simulate(20, 1, _gen(5))
    exact = _grad_log_z(KalmanFilter(model), model, obs)
    reps = 64
    obs_r = obs.expand(-1, reps, -1)
    errors = {}
    for n in (16, 256):
        pf = ParticleFilter(model, num_particles=n, gradient="stop_gradient")
        errors[n] = abs(_grad_log_z(pf, model, obs_r, _gen(n)) - exact) / abs(exact)
    assert errors[256] < 0.05, (errors, exact)
    assert errors[256] < errors[16], errors


def test_stop_gradient_leaves_the_forward_pass_unchanged(random_walk, simulate):
    model = random_walk(learnable_obs=True)
    _, obs = simulate(15, 8, _gen(6))
    plain, s1 = ParticleFilter(model, 64).run(obs, generator=_gen(7))
    stop, s2 = ParticleFilter(model, 64, gradient="stop_gradient").run(obs, generator=_gen(7))
    assert torch.allclose(plain, stop, atol=1e-6) and torch.allclose(s1.log_evidence, s2.log_evidence)


def test_soft_resampling_runs_and_gives_finite_gradients(random_walk, simulate):
    model = random_walk(learnable_obs=True)
    states, obs = simulate(20, 16, _gen(8))
    pf = ParticleFilter(model, 128, gradient="soft", soft_alpha=0.5)
    est, state = pf.run(obs, generator=_gen(9))
    loss = -state.log_evidence.mean() + ((est - states) ** 2).mean()
    loss.backward()
    grad = model.observation.scale.log.grad
    assert grad is not None and torch.isfinite(grad).all() and float(grad.abs()) > 0
    assert torch.isfinite(est).all() and float(((est.detach() - states) ** 2).sum(-1).mean().sqrt()) < 0.1


# ---------------------------------------------------------------------------------------------
# Robustness
# ---------------------------------------------------------------------------------------------
def _assert_finite(pf, state):
    for t in (state.particles, state.log_weights, state.log_evidence, pf.estimate(state), pf.ess(state),
              pf.covariance(state)):
        assert torch.isfinite(t).all()


@pytest.mark.parametrize("bad", ["outlier", "nan", "inf"])
def test_bad_observation_is_survived_and_counted(random_walk, simulate, bad):
    model = random_walk()
    states, obs = simulate(20, 4, _gen(10))
    obs = obs.clone()
    value = {"outlier": 1e3, "nan": math.nan, "inf": math.inf}[bad]
    obs[10, 1, 0] = value  # one coordinate of one row
    pf = ParticleFilter(model, 256)
    with torch.no_grad():
        state = pf.init((4,), observation=obs[0], generator=_gen(11))
        for t in range(1, 20):
            before = state
            state = pf.step(state, obs[t], generator=_gen(11 + t))
            _assert_finite(pf, state)
            if t == 10:
                assert state.collapses.tolist() == [0, 1, 0, 0]
                # the collapsed row kept its weights and evidence
                assert torch.equal(state.log_evidence[1], before.log_evidence[1])
        err = (pf.estimate(state) - states[-1]).norm(dim=-1)
    assert float(err.max()) < 0.2  # and it recovered: still tracking at the end


def test_observation_far_outside_the_prior_is_survived(random_walk):
    model = random_walk()  # prior N(0, 0.07^2)
    pf = ParticleFilter(model, 128)
    z = torch.tensor([[0.0, 0.0], [50.0, -50.0], [0.05, 0.0]])
    with torch.no_grad():
        state = pf.init((3,), observation=z, generator=_gen(12))
        _assert_finite(pf, state)
        assert state.collapses.tolist() == [0, 1, 0]
        state = pf.step(state, z, generator=_gen(13))
    _assert_finite(pf, state)
    assert state.collapses.tolist() == [0, 2, 0]
    # opting out of the underflow rule: the far row is reweighted in log space instead
    pf_log = ParticleFilter(model, 128, collapse_log_likelihood=-math.inf)
    with torch.no_grad():
        state = pf_log.init((3,), observation=z, generator=_gen(12))
    _assert_finite(pf_log, state)
    assert state.collapses.tolist() == [0, 0, 0]


def test_impossible_only_collapse_mode_and_in_place_edits(random_walk):
    pf = ParticleFilter(random_walk(), 64, collapse_log_likelihood=-math.inf)
    z = torch.tensor([[0.0, 0.0], [math.nan, 0.0]])
    with torch.no_grad():
        state = pf.init((2,), observation=z, generator=_gen(30))
    _assert_finite(pf, state)
    assert state.collapses.tolist() == [0, 1]
    # editing the log-weights in place is seen by the next call (no stale cached weights)
    lw = state.log_weights
    before = pf.estimate(state).clone()
    lw[0] = -math.inf
    lw[0, 5] = 0.0
    assert torch.allclose(pf.estimate(state)[0], state.particles[0, 5])
    assert not torch.allclose(pf.estimate(state)[0], before[0])


def test_mid_run_reset_leaves_other_rows_bit_identical(random_walk, simulate):
    model = random_walk()
    _, obs = simulate(12, 6, _gen(14))
    pf = ParticleFilter(model, 100)
    with torch.no_grad():
        state = pf.init((6,), observation=obs[0], generator=_gen(15))
        for t in range(1, 6):
            state = pf.step(state, obs[t], generator=_gen(15 + t))
        mask = torch.tensor([False, True, False, False, True, False])
        after = pf.reset(state, mask, observation=obs[6], generator=_gen(99))
    for old, new in zip(state, after):
        assert torch.equal(old[~mask], new[~mask])
    for old, new in zip(state[:3], after[:3]):  # collapses are 0 in both
        assert not torch.equal(old[mask], new[mask])
    assert torch.equal(after.collapses[mask], torch.zeros(2, dtype=torch.long))
    # the fresh rows are the prior weighted by the observation
    fresh = pf.init((2,), observation=obs[6][mask], generator=_gen(99))
    assert torch.equal(after.log_evidence[mask], fresh.log_evidence)
    # an empty mask is a no-op; a wrongly sized mask is an error
    assert pf.reset(after, torch.zeros(6, dtype=torch.bool)) is after
    with pytest.raises(ValueError, match=r"\(6,\)"):
        pf.reset(after, torch.zeros(5, dtype=torch.bool))


def test_multi_dim_batch_equals_flat_batch(random_walk, simulate):
    model = random_walk()
    _, obs = simulate(8, 6, _gen(16))
    pf = ParticleFilter(model, 64)
    with torch.no_grad():
        flat, s1 = pf.run(obs, generator=_gen(17))
        nested, s2 = pf.run(obs.reshape(8, 2, 3, 2), generator=_gen(17))
    assert torch.allclose(nested.reshape(flat.shape), flat, atol=1e-6)
    assert torch.allclose(s2.log_evidence.reshape(-1), s1.log_evidence, atol=1e-4)


def test_same_seed_same_result_and_state_rebuilt_from_tensors(random_walk, simulate):
    model = random_walk()
    _, obs = simulate(10, 4, _gen(18))
    pf = ParticleFilter(model, 64)
    a, sa = pf.run(obs, generator=_gen(19))
    b, sb = pf.run(obs, generator=_gen(19))
    assert torch.equal(a, b) and all(torch.equal(x, y) for x, y in zip(sa, sb))
    # a state whose tensors were copied (as through a tensordict) steps exactly like the original
    copy = type(sa)(*(t.clone() for t in sa))
    s1 = pf.step(sa, obs[-1], generator=_gen(20))
    e1 = pf.estimate(s1)
    s2 = pf.step(copy, obs[-1], generator=_gen(20))
    s2 = type(s2)(*(t.clone() for t in s2))
    assert all(torch.equal(x, y) for x, y in zip(s1, s2)) and torch.equal(e1, pf.estimate(s2))


def test_predict_only_step_and_public_shapes(random_walk):
    model = random_walk()
    pf = ParticleFilter(model, 50)
    state = pf.init((3,), generator=_gen(21))
    assert state.particles.shape == (3, 50, 2) and state.log_weights.shape == (3, 50)
    state = pf.step(state, None, generator=_gen(22))
    assert torch.allclose(pf.ess(state), torch.full((3,), 50.0))
    assert pf.estimate(state).shape == (3, 2) and pf.covariance(state).shape == (3, 2, 2)
    # a contiguous (user-built) cloud works as well as the filter's own layout
    state = state._replace(particles=state.particles.contiguous())
    state = pf.step(state, torch.zeros(3, 2), generator=_gen(23))
    assert torch.isfinite(pf.estimate(state)).all()


# ---------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [0, -3, 2.5, True])
def test_non_positive_particle_count_raises(random_walk, n):
    with pytest.raises(ValueError, match=f"num_particles.*{n!r}"):
        ParticleFilter(random_walk(), num_particles=n)


@pytest.mark.parametrize("threshold", [-0.1, 1.5, math.nan])
def test_ess_threshold_outside_unit_interval_raises(random_walk, threshold):
    with pytest.raises(ValueError, match=f"ess_threshold.*{threshold!r}"):
        ParticleFilter(random_walk(), ess_threshold=threshold)


def test_unknown_resampling_and_gradient_names_raise(random_walk):
    with pytest.raises(ValueError, match="'bogus'"):
        ParticleFilter(random_walk(), resampling="bogus")
    with pytest.raises(ValueError, match="'reinforce'"):
        ParticleFilter(random_walk(), gradient="reinforce")


def test_mismatched_observation_shapes_raise(random_walk):
    pf = ParticleFilter(random_walk(), 20)
    state = pf.init((4,), generator=_gen(24))
    with pytest.raises(ValueError, match=r"\(3, 2\)"):
        pf.step(state, torch.zeros(3, 2))
    with pytest.raises(ValueError, match=r"\(4, 3\)"):
        pf.step(state, torch.zeros(4, 3))
    with pytest.raises(ValueError, match=r"\(5, 2\)"):
        pf.init((4,), observation=torch.zeros(5, 2))


# ---------------------------------------------------------------------------------------------
# The range-bearing radar
# ---------------------------------------------------------------------------------------------
def test_range_bearing_wraps_the_bearing_residual_across_pi():
    obs = RangeBearingObservation(0.07, 0.05)
    # a particle just above the negative x-axis (bearing +pi - 0.01), a reading just below it (-pi + 0.01)
    particle = torch.tensor([[[-2.0 * math.cos(0.01), 2.0 * math.sin(0.01)]]])
    reading = torch.tensor([[2.0, -math.pi + 0.01]])
    residual = obs.residual(reading, obs.predict(particle[0]))
    assert torch.allclose(residual, torch.tensor([[0.0, 0.02]]), atol=1e-5)
    at_peak = obs.log_likelihood(torch.tensor([[2.0, math.pi - 0.01]]), particle)
    across = obs.log_likelihood(reading, particle)
    assert float(at_peak - across) == pytest.approx(0.5 * (0.02 / 0.05) ** 2, abs=1e-3)
    # the fast log-likelihood equals the generic residual/predict path
    g = _gen(25)
    cloud = 3 * torch.randn(4, 50, 2, generator=g)
    z = torch.stack([3 * torch.rand(4, generator=g), (2 * torch.rand(4, generator=g) - 1) * math.pi], -1)
    r = obs.residual(z.unsqueeze(-2), obs.predict(cloud)) / obs.scale()
    generic = -0.5 * (r**2).sum(-1) - obs.scale().log().sum() - math.log(2 * math.pi)
    assert torch.allclose(obs.log_likelihood(z, cloud), generic, atol=1e-4)
    assert torch.allclose(wrap_angle(torch.tensor([math.pi + 0.1, -math.pi - 0.1, 3 * math.pi])),
                          torch.tensor([-math.pi + 0.1, math.pi - 0.1, -math.pi]), atol=1e-5)


def test_pf_tracks_on_the_radar_model():
    model, states, obs = simulate_radar_track(30, 32, _gen(26))
    with torch.no_grad():
        est, state = ParticleFilter(model, 300).run(obs, generator=_gen(27))
    naive = model.observation.invert(obs)
    rmse = lambda m: float(((m - states) ** 2).sum(-1).mean().sqrt())  # noqa: E731
    assert rmse(est) < 0.6 * rmse(naive), (rmse(est), rmse(naive))
    assert int(state.collapses.sum()) == 0
