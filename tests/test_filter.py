"""The batched particle filter (torchpf.filter).

The oracle is the Kalman filter on the 2-D linear-Gaussian random walk of ``conftest.py``
(process 0.07, Cartesian observation 0.05). Every draw uses a seeded ``torch.Generator``.
"""

from __future__ import annotations

import math

import pytest
import torch
from conftest import simulate_radar_track
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import step_mdp

from envs.grid import GridNavEnv
from torchpf import FilterState, KalmanFilter, ParticleFilter, ParticleFilterTransform, resampling
from torchpf.models import (
    GaussianPrior,
    LinearGaussianDynamics,
    LinearGaussianObservation,
    OptimalProposalModel,
    RangeBearingObservation,
    StateSpaceModel,
    wrap_angle,
)


def _gen(seed):
    return torch.Generator().manual_seed(seed)


# ---------------------------------------------------------------------------------------------
# The optimal proposal (torchpf.models.OptimalProposalModel)
# ---------------------------------------------------------------------------------------------
def _optimal(process=0.07, obs=0.05, prior=0.07):
    return OptimalProposalModel(GaussianPrior(torch.zeros(2), prior), LinearGaussianDynamics(2, process),
                                LinearGaussianObservation(2, obs))


def test_optimal_proposal_tracks_the_kalman_filter_closer_than_the_bootstrap_at_few_particles(random_walk,
                                                                                                simulate):
    _, obs = simulate(30, 256, _gen(0))
    km, kstate = KalmanFilter(random_walk()).run(obs)
    optimal, ostate = ParticleFilter(_optimal(), num_particles=30).run(obs, generator=_gen(1))
    bootstrap, bstate = ParticleFilter(random_walk(), num_particles=30).run(obs, generator=_gen(1))
    gap_optimal = (optimal - km).square().mean().sqrt()
    gap_bootstrap = (bootstrap - km).square().mean().sqrt()
    assert gap_optimal < 0.6 * gap_bootstrap
    # its evidence is the exact log-likelihood's estimate with a far smaller downward bias
    bias_optimal = float((ostate.log_evidence - kstate.log_evidence).mean())
    bias_bootstrap = float((bstate.log_evidence - kstate.log_evidence).mean())
    assert -1.0 < bias_optimal < 0.0 and bias_optimal > 0.2 * bias_bootstrap


def test_optimal_proposal_passes_an_exact_reading_through_however_far_the_prediction_misses():
    pf = ParticleFilter(_optimal(process=1.0, obs=1e-4), num_particles=16)
    state = pf.init((4,), generator=_gen(0))
    z = torch.tensor([[500.0, -300.0], [0.0, 0.0], [1e3, 1e3], [-2.0, 7.0]])
    state = pf.step(state, z, generator=_gen(1))
    assert torch.allclose(pf.estimate(state), z, atol=1e-2)
    assert torch.isfinite(state.log_weights).all()


def test_optimal_proposal_predicts_only_where_the_reading_is_not_finite_and_counts_the_collapse():
    pf = ParticleFilter(_optimal(), num_particles=16)
    state = pf.init((3,), generator=_gen(0))
    z = torch.tensor([[0.1, 0.1], [float("nan"), 0.0], [float("inf"), float("inf")]])
    new = pf.step(state, z, generator=_gen(1))
    assert torch.isfinite(new.particles).all() and torch.isfinite(pf.estimate(new)).all()
    assert new.collapses.tolist() == [0, 1, 1]


def test_optimal_proposal_refuses_an_observation_it_cannot_invert():
    with pytest.raises(ValueError, match="RangeBearingObservation"):
        OptimalProposalModel(GaussianPrior(torch.zeros(2), 1.0), LinearGaussianDynamics(2, 0.1),
                             RangeBearingObservation(0.07, 0.05))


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


def test_soft_gradient_is_close_to_the_kalman_gradient(random_walk, simulate):
    # Soft resampling is biased but keeps the gradient through the resampled weights (w[a] / q[a]):
    # within 10 % of the exact gradient here, where detaching the weights at resampling is ~30 % off.
    model = random_walk(obs_sigma=0.08, learnable_obs=True)
    _, obs = simulate(20, 1, _gen(5))
    exact = _grad_log_z(KalmanFilter(model), model, obs)
    obs_r = obs.expand(-1, 64, -1)
    soft = _grad_log_z(ParticleFilter(model, 256, gradient="soft", soft_alpha=0.5), model, obs_r, _gen(256))
    detached = _grad_log_z(ParticleFilter(model, 256), model, obs_r, _gen(256))
    assert abs(soft / exact - 1) < 0.10, (soft, exact)
    assert abs(detached / exact - 1) > 0.20, (detached, exact)


def _labelled_state(log_weights):
    """A state whose particle i of every row sits at (i, -i): ancestors can be read off the particles."""
    b, n = log_weights.shape
    ids = torch.arange(n, dtype=torch.float32)
    particles = torch.stack([ids, -ids], -1).expand(b, n, 2).clone()
    return FilterState(particles, resampling.normalise(log_weights), torch.zeros(b), torch.zeros(b, dtype=torch.long))


def test_soft_resampling_weights_are_w_over_q_of_the_ancestors(random_walk):
    n, alpha = 50, 0.3
    lw = 3 * torch.randn(4000, n, generator=_gen(40))
    lw[::10] *= 0.02  # every tenth row is nearly uniform: ESS above N / 2, kept as it is
    lw = resampling.normalise(lw)
    pf = ParticleFilter(random_walk(), n, gradient="soft", soft_alpha=alpha)
    state = _labelled_state(lw)
    kept = pf.ess(state) >= n / 2
    assert kept[::10].all() and not kept.reshape(400, 10)[:, 1:].any()
    new = pf.maybe_resample(state, generator=_gen(41))
    assert torch.equal(new.log_weights[kept], state.log_weights[kept])
    assert torch.equal(new.particles[kept], state.particles[kept])
    lw, new = lw[~kept], FilterState(*(t[~kept] for t in new))
    a = new.particles[..., 0].long()
    w = lw.exp()
    q = alpha * w + (1 - alpha) / n
    expected = w.gather(-1, a) / q.gather(-1, a)
    torch.testing.assert_close(new.log_weights.exp(), expected / expected.sum(-1, keepdim=True), rtol=1e-4, atol=1e-7)
    # and the ancestors are drawn from q (not from w): mean offspring counts N q within 4 standard errors
    counts = torch.zeros(a.shape).scatter_add_(-1, a, torch.ones_like(a, dtype=torch.float32))
    mean_q = q.mean(0) * n
    se = (counts.var(0) / a.shape[0]).sqrt()
    assert ((counts.mean(0) - mean_q).abs() < 4 * se + 1e-3).all()
    assert ((counts.mean(0) - w.mean(0) * n).abs() > 4 * se).any()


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


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_bad_control_keeps_the_row_and_counts_a_collapse(random_walk, simulate, bad):
    model = random_walk()
    states, obs = simulate(12, 4, _gen(42))
    controls = 0.01 * torch.randn(12, 4, 2, generator=_gen(43))
    broken = controls.clone()
    broken[6, 2, 1] = bad
    pf = ParticleFilter(model, 128)

    def run(u):
        with torch.no_grad():
            out = [pf.init((4,), observation=obs[0], generator=_gen(44))]
            gen = _gen(45)
            for t in range(1, 12):
                out.append(pf.step(out[-1], obs[t], u[t], generator=gen))
        return out

    finite = controls.clone()
    finite[6, 2] = 0.0  # what the filter puts in place of a failed control (its draws are still made)
    fixed, failed = run(finite), run(broken)
    for t, state in enumerate(failed):
        _assert_finite(pf, state)
        assert state.collapses.tolist() == ([0, 0, 1, 0] if t >= 6 else [0, 0, 0, 0])
    before, at = failed[5], failed[6]
    for field in ("particles", "log_weights", "log_evidence", "weights", "ess"):  # row 2 kept its cloud
        assert torch.equal(getattr(at, field)[2], getattr(before, field)[2]), field
    for old, new in zip(fixed[6], at):  # the other rows stepped as they would have (same draws)
        assert torch.equal(old[[0, 1, 3]], new[[0, 1, 3]])
    assert float((pf.estimate(failed[-1]) - states[-1]).norm(dim=-1).max()) < 0.2  # and row 2 recovered


def test_bad_control_through_the_grid_transform():
    env = GridNavEnv(batch_size=[3], seed=0)
    model = env.state_space_model()
    model.displacements = model.displacements.clone()
    model.displacements[0] = math.nan  # action 0 now maps to a NaN control, the env itself moves as usual
    tenv = TransformedEnv(env, ParticleFilterTransform(model=model, num_particles=64, seed=0))
    td = tenv.reset()
    for t in range(3):
        action = torch.tensor([5, 0, 5]) if t == 1 else torch.tensor([5, 5, 5])
        out = tenv.step(td.set("action", action))
        nxt = out["next"]
        for key in ("observation", ("pf", "ess"), ("pf", "log_evidence"), ("pf", "_particles"), ("pf", "_log_weights")):
            assert torch.isfinite(nxt[key]).all(), key
        assert nxt["pf", "collapses"].reshape(-1).tolist() == ([0, 1, 0] if t >= 1 else [0, 0, 0])
        if t == 1:  # row 1 kept its cloud
            assert torch.equal(nxt["pf", "_particles"][1], td["pf", "_particles"][1])
            assert torch.equal(nxt["pf", "_log_weights"][1], td["pf", "_log_weights"][1])
        td = step_mdp(out)


def test_resampling_decision_per_row_on_a_batch_with_mixed_ess(random_walk):
    n = 100
    g = _gen(46)
    peaked = 4 * torch.randn(3, n, generator=g)   # ESS ~ 3-10 < N / 2
    flat = 0.3 * torch.randn(3, n, generator=g)   # ESS ~ 90 > N / 2
    lw = torch.stack([peaked[0], flat[0], peaked[1], flat[1], flat[2], peaked[2]])
    state = _labelled_state(lw)
    pf = ParticleFilter(random_walk(), n)
    ess = pf.ess(state)
    below = ess < 0.5 * n
    assert below.tolist() == [True, False, True, False, False, True], ess
    torch.testing.assert_close(ess, resampling.effective_sample_size(lw), rtol=1e-5, atol=0)
    new = pf.maybe_resample(state, generator=_gen(47))
    assert torch.equal(new.particles[~below], state.particles[~below])
    assert torch.equal(new.log_weights[~below], state.log_weights[~below])
    assert torch.equal(new.log_weights[below], torch.full((3, n), -math.log(n)))
    # the resampled rows are systematic draws from their own weights: counts in {floor(N w), ceil(N w)}
    counts = torch.zeros(3, n).scatter_add_(-1, new.particles[below][..., 0].long(), torch.ones(3, n))
    nw = n * state.log_weights[below].exp()
    assert ((counts >= torch.floor(nw - 1e-4)) & (counts <= torch.ceil(nw + 1e-4))).all()
    assert not torch.equal(new.particles[below], state.particles[below])


def test_weighted_covariance_against_a_hand_computation(random_walk):
    particles = torch.tensor([[[0.0, 0.0], [2.0, 0.0], [0.0, 4.0], [2.0, 4.0]],
                              [[1.0, 1.0], [1.0, 1.0], [3.0, -1.0], [-1.0, 3.0]]])
    weights = torch.tensor([[0.1, 0.2, 0.3, 0.4], [0.5, 0.25, 0.125, 0.125]])
    state = FilterState(particles, weights.log(), torch.zeros(2), torch.zeros(2, dtype=torch.long))
    pf = ParticleFilter(random_walk(), 4)
    # row 0: mean (1.2, 2.8); var x = 0.6 * 4 - 1.2^2 = 0.96; var y = 0.7 * 16 - 2.8^2 = 3.36;
    #        cov = E[xy] - 1.2 * 2.8 = 0.4 * 8 - 3.36 = -0.16
    # row 1: mean (1, 1); deviations (0, 0), (0, 0), (2, -2), (-2, 2) with weight 1/8 each: var 1, cov -1
    expected = torch.tensor([[[0.96, -0.16], [-0.16, 3.36]], [[1.0, -1.0], [-1.0, 1.0]]])
    torch.testing.assert_close(pf.covariance(state), expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(pf.estimate(state), torch.tensor([[1.2, 2.8], [1.0, 1.0]]))


@pytest.mark.parametrize("sensor", ["cartesian", "radar"])
def test_kalman_covariance_untouched_by_a_nan_reading(random_walk, sensor):
    model = random_walk() if sensor == "cartesian" else simulate_radar_track(2, 3, _gen(48))[0]
    kf = KalmanFilter(model)
    z0 = torch.tensor([[0.0, 0.0], [0.05, 0.0], [0.0, 0.05]]) if sensor == "cartesian" else \
        torch.tensor([[8.5, 0.8], [8.4, 0.78], [8.5, 0.79]])
    state = kf.predict(kf.init((3,), observation=z0))
    z = z0.clone()
    z[1, 0] = math.nan
    after = kf.update(state, z)
    assert torch.equal(after.cov[1], state.cov[1]) and torch.equal(after.mean[1], state.mean[1])
    assert torch.equal(after.log_evidence[1], state.log_evidence[1])
    assert after.collapses.tolist() == [0, 1, 0]
    for row in (0, 2):  # the finite readings were used: the covariance shrank
        assert (torch.diagonal(after.cov[row]) < torch.diagonal(state.cov[row])).all()
    assert torch.isfinite(after.cov).all() and torch.isfinite(after.mean).all()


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


def test_impossible_only_collapse_mode_and_edited_states(random_walk):
    pf = ParticleFilter(random_walk(), 64, collapse_log_likelihood=-math.inf)
    z = torch.tensor([[0.0, 0.0], [math.nan, 0.0]])
    with torch.no_grad():
        state = pf.init((2,), observation=z, generator=_gen(30))
    _assert_finite(pf, state)
    assert state.collapses.tolist() == [0, 1]
    # a state built from edited log-weights derives its weights and ESS from them (nothing stale)
    lw = state.log_weights.clone()
    lw[0] = -math.inf
    lw[0, 5] = 0.0
    edited = state._replace(log_weights=lw)
    assert edited.weights is None and state.weights is not None
    assert torch.allclose(pf.estimate(edited)[0], state.particles[0, 5])
    assert float(pf.ess(edited)[0]) == 1.0 and float(pf.ess(state)[0]) > 1.0
    assert not torch.allclose(pf.estimate(state)[0], state.particles[0, 5])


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


@pytest.mark.parametrize("case", ["systematic", "threshold_0.2", "stratified", "multinomial", "residual",
                                  "radar_bad_control", "model_batch_shape", "stop_gradient", "rebuilt"])
def test_chunked_step_equals_one_chunk(random_walk, simulate, monkeypatch, case):
    # 40 rows in chunks of 16, 16 and 8 give bit for bit the states of one chunk: every chunk is
    # resampled before any is predicted, and chunks of 16 rows draw the noise of one draw.
    import torchpf.filter as filter_module

    n, rows, steps = 64, 40, 6
    model, controls, batch = random_walk(), None, (rows,)
    _, obs = simulate(steps, rows, _gen(50))
    if case == "radar_bad_control":
        model, obs, controls = _radar_with_controls(steps, rows, _gen(51))
        controls = controls.clone()
        controls[3, 20, 0] = math.nan
    elif case == "model_batch_shape":  # 40 envs of 3 filters each
        model = StateSpaceModel(model.prior, model.dynamics, model.observation, batch_shape=(3,))
        obs = simulate(steps, 3 * rows, _gen(50))[1].reshape(steps, rows, 3, 2)
        batch = (rows, 3)
    pf = ParticleFilter(random_walk(learnable_obs=True) if case == "stop_gradient" else model, n,
                        resampling=case if case in resampling.SCHEMES else "systematic",
                        ess_threshold=0.2 if case == "threshold_0.2" else 0.5,
                        gradient="stop_gradient" if case == "stop_gradient" else None)

    probe = FilterState(torch.zeros(*batch, n, 2), torch.zeros(*batch, n), torch.zeros(batch),
                        torch.zeros(batch, dtype=torch.long))

    @torch.no_grad()
    def run(chunk_particles):
        monkeypatch.setattr(filter_module, "CHUNK_PARTICLES", chunk_particles)
        chunks = pf._chunks(probe, obs[1], None)
        assert (chunks is None) if chunk_particles > 10**8 else (len(chunks) == 3)
        gen = _gen(52)
        state = pf.init(batch, observation=obs[0], generator=gen)
        for t in range(1, steps):
            if case == "rebuilt":  # from the stored tensors alone, as through a tensordict
                state = FilterState(*state)
            state = pf.step(state, obs[t], None if controls is None else controls[t], generator=gen)
        return state

    one, chunked = run(10**9), run(16 * n * (3 if case == "model_batch_shape" else 1))
    for a, b in zip((*one, one.weights, one.ess), (*chunked, chunked.weights, chunked.ess)):
        assert a.shape == b.shape and torch.equal(a, b)
    assert chunked.particles.transpose(-1, -2).is_contiguous()  # the particle-last layout is kept
    if case == "stop_gradient":  # a step that may need a gradient is never chunked (chunks are written in place)
        assert pf._chunks(probe, obs[1], None) is None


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


# ---------------------------------------------------------------------------------------------
# Pinned outputs: fixed-seed runs recorded from the filter before its speed work
# ---------------------------------------------------------------------------------------------
def _radar_with_controls(steps, batch, generator):
    """A radar track driven by known controls (the grid's shape of problem)."""
    start = torch.tensor([6.0, 6.0])
    model = StateSpaceModel(GaussianPrior(start, 0.07), LinearGaussianDynamics(2, 0.07),
                            RangeBearingObservation(0.07, 0.05))
    t = torch.arange(steps, dtype=torch.float32)[:, None]
    controls = 0.3 * torch.stack([torch.cos(t + torch.arange(batch)), torch.sin(t + torch.arange(batch))], -1)
    x = start + 0.07 * torch.randn(batch, 2, generator=generator)
    zs = [model.observation.sample(x, generator=generator)]
    for k in range(1, steps):
        x = x + controls[k] + 0.07 * torch.randn(batch, 2, generator=generator)
        zs.append(model.observation.sample(x, generator=generator))
    return model, torch.stack(zs), controls


def _pinned_run(case, random_walk, simulate):
    """The outputs of one pinned case: per-step estimates summed over rows ``[T, D]``, the final
    estimate, log-evidence, ESS and collapse count, and a gradient where the case has one."""
    grad_param = None
    if case in ("systematic", "stratified", "multinomial", "residual", "threshold_0.2", "float64"):
        dtype = torch.float64 if case == "float64" else torch.float32
        model = random_walk(dtype=dtype)
        _, obs = simulate(12, 6, _gen(0), dtype=dtype)
        scheme = case if case in resampling.SCHEMES else "systematic"
        pf = ParticleFilter(model, 64, resampling=scheme, ess_threshold=0.2 if case == "threshold_0.2" else 0.5)
        with torch.no_grad():
            est, state = pf.run(obs, generator=_gen(1))
    elif case == "radar_controls":
        model, obs, controls = _radar_with_controls(10, 5, _gen(2))
        with torch.no_grad():
            est, state = ParticleFilter(model, 100).run(obs, controls, generator=_gen(3))
    elif case in ("stop_gradient", "soft"):
        model = random_walk(obs_sigma=0.08, learnable_obs=True)
        _, obs = simulate(10, 4, _gen(4))
        pf = ParticleFilter(model, 64, gradient=case, soft_alpha=0.5)
        est, state = pf.run(obs, generator=_gen(5))
        grad_param = model.observation.scale.log
        grad_param.grad = None
        (state.log_evidence.mean() + est.sum()).backward()
    elif case == "collapse_reset_predict":
        model = random_walk()
        _, obs = simulate(12, 4, _gen(6))
        obs = obs.clone()
        obs[4, 1, 0] = math.nan
        obs[6, 2] = 1e3
        pf = ParticleFilter(model, 64)
        gen = _gen(7)
        estimates = []
        with torch.no_grad():
            state = pf.init((4,), observation=obs[0], generator=gen)
            estimates.append(pf.estimate(state))
            for t in range(1, 12):
                if t == 7:
                    state = pf.reset(state, torch.tensor([True, False, False, True]), observation=obs[t],
                                     generator=gen)
                else:
                    state = pf.step(state, None if t == 5 else obs[t], generator=gen)
                estimates.append(pf.estimate(state))
        est = torch.stack(estimates)
    else:
        raise KeyError(case)
    out = {"estimates": est.detach().sum(1), "final": est.detach()[-1], "log_evidence": state.log_evidence.detach(),
           "ess": ParticleFilter.ess(state).detach(),
           "collapses": state.collapses}
    if grad_param is not None:
        out["grad"] = grad_param.grad.detach().clone()
    return out


# Recorded with torch 2.13 (CPU, one thread) before the filter's speed work.
PINNED = {
    'systematic': {
        'estimates': [-0.165413797, 0.0656339228, -0.413545191, -0.165087923, -0.179971397, 0.0289143696,
            -0.348377466, 0.118306167, -0.491670579, 0.132945463, -0.508645535, 0.496346056, -0.215408415,
            0.367892772, -0.383891165, 0.619924843, -0.51720655, 0.223304033, -0.361747682, 0.193619311,
            -0.244823188, 0.0853116512, 0.0490615666, 0.139126256],
        'final': [0.396749973, 0.49936682, 0.11018151, -0.262302279, 0.257623941, 0.0614029691, 0.169191867,
            -0.0359276943, -0.357027382, 0.112124607, -0.527658343, -0.23553817],
        'log_evidence': [14.2270641, 13.4653034, 18.3265839, 28.9303894, 22.4608383, 26.032856],
        'ess': [4.76157522, 5.69988823, 7.40696573, 27.9115086, 21.8785973, 29.9958534],
        'collapses': [0, 0, 0, 0, 0, 0],
    },
    'stratified': {
        'estimates': [-0.165413797, 0.0656339228, -0.385104656, -0.165044412, -0.198769465, 0.0381989293,
            -0.378517449, 0.115428932, -0.61082989, 0.0708513409, -0.591490209, 0.431726575, -0.253766328,
            0.418518275, -0.415711939, 0.604600906, -0.505470335, 0.288643092, -0.334414065, 0.283541769,
            -0.248662964, 0.108523272, 0.0466356128, 0.0878668576],
        'final': [0.39524284, 0.484860986, 0.0904750824, -0.281437695, 0.276606351, 0.0485761724, 0.160050049,
            -0.0416457802, -0.351344258, 0.118218705, -0.524394453, -0.24070552],
        'log_evidence': [13.9146538, 11.8180847, 13.4553986, 29.3341637, 23.5383911, 27.0329056],
        'ess': [3.73036885, 4.75160122, 11.2468224, 27.2528515, 23.5343895, 30.2806644],
        'collapses': [0, 0, 0, 0, 0, 0],
    },
    'multinomial': {
        'estimates': [-0.165413797, 0.0656339228, -0.370619506, -0.200826272, -0.18140468, 0.0237012729,
            -0.350047857, 0.12106216, -0.556163788, 0.0867128223, -0.592376769, 0.410703927, -0.278582513,
            0.410500884, -0.395938814, 0.600336194, -0.488078147, 0.212575123, -0.309173107, 0.205037117,
            -0.274398983, 0.115727924, 0.0328068882, 0.0782924965],
        'final': [0.373133481, 0.451477051, 0.10194701, -0.23800154, 0.270378888, 0.0490239225, 0.157296672,
            -0.0639915839, -0.345457733, 0.12065237, -0.524491429, -0.240867734],
        'log_evidence': [12.6727734, 12.2998505, 15.293375, 28.5928059, 22.9687576, 27.344841],
        'ess': [1.62451053, 6.27115393, 11.9617376, 26.8826599, 21.7665367, 26.1214199],
        'collapses': [0, 0, 0, 0, 0, 0],
    },
    'residual': {
        'estimates': [-0.165413797, 0.0656339228, -0.390151083, -0.16800493, -0.164528653, 0.0210448913,
            -0.356789768, 0.0920523405, -0.528676629, 0.0937119424, -0.553395331, 0.413135529, -0.275126278,
            0.368217975, -0.426344931, 0.597381353, -0.448878109, 0.242006868, -0.314558387, 0.250433624,
            -0.249931738, 0.122061148, 0.124315634, 0.0753615871],
        'final': [0.412591606, 0.435325861, 0.156890541, -0.239064232, 0.267783314, 0.0532399677, 0.158303782,
            -0.0434242859, -0.357406318, 0.110849366, -0.513847291, -0.241565093],
        'log_evidence': [13.4779835, 13.9698935, 16.117981, 28.0991287, 23.0153255, 26.347744],
        'ess': [2.36728883, 8.51681232, 8.9999361, 27.8366909, 27.2368526, 15.087121],
        'collapses': [0, 0, 0, 0, 0, 0],
    },
    'threshold_0.2': {
        'estimates': [-0.165413797, 0.0656339228, -0.308222324, -0.13735725, -0.179520413, -0.0273768473,
            -0.358236909, 0.0847734287, -0.625684083, 0.158148155, -0.61327076, 0.460316092, -0.3076334, 0.430786699,
            -0.421735704, 0.587455273, -0.478464752, 0.306681007, -0.227195695, 0.26317516, -0.229102463,
            0.112521634, 0.189388186, 0.0653973892],
        'final': [0.474957228, 0.419060767, 0.144158199, -0.23321943, 0.269039035, 0.0408187248, 0.159511045,
            -0.0489266887, -0.336222172, 0.123949744, -0.522055149, -0.236285746],
        'log_evidence': [13.0088453, 16.8319931, 7.15086842, 30.7020779, 23.0890198, 25.3367348],
        'ess': [1.0158323, 8.0747776, 12.1620283, 18.4711876, 10.8886852, 14.5780478],
        'collapses': [0, 0, 0, 0, 0, 0],
    },
    'float64': {
        'estimates': [-0.157455114, 0.0389490732, -0.365046056, -0.17128049, -0.144195784, 0.0163814837,
            -0.371055676, 0.0989884607, -0.501024253, 0.110847411, -0.559410991, 0.476746747, -0.258846403,
            0.437124676, -0.370561741, 0.59395908, -0.493369809, 0.277668446, -0.247898228, 0.247753442, -0.25755791,
            0.0856702325, 0.115479469, 0.0326131561],
        'final': [0.419930356, 0.435043924, 0.116804319, -0.271257883, 0.286586573, 0.0378553643, 0.160466232,
            -0.0560167319, -0.342807627, 0.1119992, -0.525500383, -0.225010717],
        'log_evidence': [15.1849385, 14.2228454, 12.862745, 27.7168745, 21.8875055, 26.0286623],
        'ess': [1.25935349, 7.29336632, 9.34462847, 32.0604814, 23.3231104, 14.4717068],
        'collapses': [0, 0, 0, 0, 0, 0],
    },
    'radar_controls': {
        'estimates': [29.9959564, 29.9822483, 29.4656677, 29.9250679, 29.0857677, 29.6373463, 29.2521477, 29.3016319,
            29.3962574, 29.0993004, 29.6075611, 29.4436378, 29.4461727, 29.9426079, 29.1951847, 30.1931248,
            29.1481972, 29.9158459, 28.9500332, 29.575016],
        'final': [5.67912817, 6.61128187, 5.33381796, 5.93236303, 5.54153776, 5.68495655, 6.12623167, 5.64834547,
            6.26931667, 5.69806671],
        'log_evidence': [26.4631538, 20.0368977, 26.1366463, 20.6458912, 27.7435455],
        'ess': [72.0028534, 28.2581596, 49.0398712, 34.609745, 68.193428],
        'collapses': [0, 0, 0, 0, 0],
    },
    'stop_gradient': {
        'estimates': [-0.00698367506, 0.0819722041, -0.0781384781, 0.192696378, -0.0206975788, 0.330334693,
            0.028203398, 0.495584935, 0.0210814923, 0.550114393, 0.0209008753, 0.569630861, -0.10860616, 0.607144058,
            -0.0676131248, 0.477409661, -0.00844328105, 0.398103535, -0.0884742141, 0.335735977],
        'final': [-0.219978958, 0.32321322, -0.0228351634, -0.11139781, 0.231143102, -0.032105349, -0.0768031925,
            0.156025916],
        'log_evidence': [18.1963882, 16.1309681, 20.3684978, 16.7173042],
        'ess': [26.6885719, 28.4848785, 39.5073586, 6.32592106],
        'collapses': [0, 0, 0, 0],
        'grad': -7.2030611,
    },
    'soft': {
        'estimates': [-0.00698367506, 0.0819722041, -0.0632579625, 0.19590646, -0.0303909928, 0.361446142,
            0.0375635177, 0.504283369, 0.0254074335, 0.612173557, 0.0162932575, 0.530001223, -0.0769832134,
            0.586094439, -0.05806835, 0.519587934, 0.00300715864, 0.442018747, -0.0274180062, 0.325746179],
        'final': [-0.25265789, 0.313809276, 0.0161799714, -0.0852942914, 0.234489396, -0.0311363265, -0.025429491,
            0.128367513],
        'log_evidence': [18.175808, 14.5857725, 19.9388046, 18.113821],
        'ess': [28.2695484, 14.2857037, 26.3637581, 7.87360191],
        'collapses': [0, 0, 0, 0],
        'grad': -5.23766851,
    },
    'collapse_reset_predict': {
        'estimates': [0.0220659189, -0.152118728, -0.0988978967, -0.089417018, -0.298011482, -0.238265336,
            -0.139803991, -0.309629053, -0.330799252, -0.365762621, -0.329588503, -0.361785471, -0.711474299,
            -0.221887827, -0.442724973, -0.310707003, -0.643775761, -0.502412438, -0.594569981, -0.507811487,
            -0.613332868, -0.419357836, -0.717801332, -0.643411517],
        'final': [-0.281937748, -0.196836039, -0.155218989, -0.235671133, -0.482003391, -0.0605993643, 0.201358765,
            -0.150304988],
        'log_evidence': [-1.32327318, 17.6242218, 11.5114784, 12.2034216],
        'ess': [4.84853649, 5.55354548, 6.26589108, 30.5358295],
        'collapses': [0, 1, 1, 0],
    },
}


@pytest.mark.parametrize("case", list(PINNED))
def test_pinned_fixed_seed_outputs(random_walk, simulate, case):
    # Float tolerance only: the draws, the resampling decisions and every ancestor must be the same
    # (one different ancestor moves a 64-particle mean by ~1e-3, far outside these bounds).
    got = _pinned_run(case, random_walk, simulate)
    assert set(got) == set(PINNED[case])
    for key, expected in PINNED[case].items():
        value = got[key]
        if key == "collapses":
            assert value.tolist() == expected, key
            continue
        want = torch.tensor(expected, dtype=torch.float64).reshape(value.shape)
        assert torch.allclose(value.double(), want, rtol=1e-5, atol=1e-5), (key, value, want)
