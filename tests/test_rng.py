"""Generators per block of rows (torchpf.rng.BlockGenerators): each block of a batch draws what it draws alone.

The oracle is always the block run alone, as its own batch, with a fresh generator seeded like the block's.
"""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torch import Tensor
from torchrl.envs import TransformedEnv

from envs.car import CarEnv
from envs.grid import GridNavEnv
from tests.labelled_generators import CudaLabelled
from torchpf import BlockGenerators, FilterState, ParticleFilter, ParticleFilterTransform, resampling, rng
from torchpf.models import StateSpaceModel

SEEDS, SIZES = (11, 12), (5, 3)


def _blocks(seeds=SEEDS, sizes=SIZES, offset=0):
    return BlockGenerators([torch.Generator().manual_seed(s + offset) for s in seeds], sizes)


def _alone(k, offset=0):
    return torch.Generator().manual_seed(SEEDS[k] + offset)


def _rows(k, factor=1):
    start = sum(SIZES[:k]) * factor
    return slice(start, start + SIZES[k] * factor)


# -- the draws -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("factor", [1, 3])
@pytest.mark.parametrize("kind", ["randn", "rand", "multinomial"])
def test_each_block_draws_its_rows_from_its_own_generator(kind, factor):
    rows = sum(SIZES) * factor
    probs = torch.rand(rows, 7, generator=torch.Generator().manual_seed(0))

    def draw(generator, block=slice(None)):
        if kind == "multinomial":
            return rng.multinomial(probs[block], 9, replacement=True, generator=generator)
        shape = (probs[block].shape[0], 4, 6)
        return getattr(rng, kind)(shape, generator, dtype=torch.float64)

    blocks = _blocks()
    together = draw(blocks)
    again = draw(blocks)  # the block generators advance as each block's own does
    for k in range(len(SEEDS)):
        gen = _alone(k)
        assert torch.equal(together[_rows(k, factor)], draw(gen, _rows(k, factor)))
        assert torch.equal(again[_rows(k, factor)], draw(gen, _rows(k, factor)))
    plain = torch.Generator().manual_seed(SEEDS[1])  # a plain generator is torch's own draw
    assert torch.equal(rng.randn((4, 3), plain), torch.randn((4, 3), generator=torch.Generator().manual_seed(SEEDS[1])))


@pytest.mark.parametrize("kind", ["randn", "rand", "multinomial", "multinomial-without-replacement"])
def test_three_blocks_each_draw_their_own_rows(kind):
    sizes, seeds = (2, 3, 4), (5, 6, 7)
    probs = torch.rand(9, 6, generator=torch.Generator().manual_seed(0))

    def draw(generator, rows=slice(None)):
        if kind == "multinomial":
            return rng.multinomial(probs[rows], 8, replacement=True, generator=generator)
        if kind == "multinomial-without-replacement":  # torch's default
            return rng.multinomial(probs[rows], 4, generator=generator)
        return getattr(rng, kind)((probs[rows].shape[0], 5), generator)

    together = draw(BlockGenerators([torch.Generator().manual_seed(s) for s in seeds], sizes))
    starts = (0, 2, 5, 9)
    for k, seed in enumerate(seeds):
        rows = slice(starts[k], starts[k + 1])
        assert torch.equal(together[rows], draw(torch.Generator().manual_seed(seed), rows))
    if kind == "multinomial-without-replacement":
        assert all(len(set(r.tolist())) == 4 for r in together)


def test_select_of_rows_in_the_first_block_only_gives_the_others_none():
    assert _blocks().select(torch.tensor([0, 3]), 8).sizes == [2, 0]


def test_a_block_of_no_rows_draws_nothing():
    blocks = _blocks(sizes=(0, 3))
    x = rng.randn((6, 2), blocks)
    assert torch.equal(x, torch.randn((6, 2), generator=_alone(1)))
    assert torch.equal(blocks.generators[0].get_state(), _alone(0).get_state())


def test_rows_last_draws_each_blocks_columns_as_its_own_draw():
    x = rng.randn((2, 8), _blocks(), dim=-1)
    for k in range(2):
        assert torch.equal(x[:, _rows(k)], torch.randn((2, SIZES[k]), generator=_alone(k)))
    assert torch.equal(rng.randn((2, 8), torch.Generator().manual_seed(1), dim=-1),
                       torch.randn((2, 8), generator=torch.Generator().manual_seed(1)))  # plain: torch's own


def test_select_counts_the_rows_of_each_block():
    # 8 envs of 2 filters each: flat rows 0-9 are block 0's, 10-15 block 1's.
    chosen = torch.tensor([0, 7, 9, 10, 15])
    assert _blocks().select(chosen, 16).sizes == [3, 2]
    assert rng.select(None, chosen, 16) is None
    plain = torch.Generator()
    assert rng.select(plain, chosen, 16) is plain
    sub = _blocks().select(chosen, 16)
    x = rng.rand((5, 4), sub)
    assert torch.equal(x[3:], torch.rand((2, 4), generator=_alone(1)))
    none = _blocks().select(torch.tensor([], dtype=torch.long), 16)  # no rows: nothing is drawn
    assert rng.randn((0, 3), none).shape == (0, 3)


@pytest.mark.parametrize("bad, message", [
    (lambda: BlockGenerators([], []), "^BlockGenerators needs at least one generator, got none$"),
    (lambda: BlockGenerators([torch.Generator()], [1, 2]), "one size per generator"),
    (lambda: BlockGenerators([torch.Generator(), 3], [1, 2]),
     "^BlockGenerators takes torch.Generator objects, got int$"),
    (lambda: BlockGenerators([torch.Generator()], [1.5]), "must be ints, got \\[1.5\\]"),
    (lambda: BlockGenerators([torch.Generator()] * 2, [-1, 2]), "got \\[-1, 2\\]"),
    (lambda: BlockGenerators([torch.Generator()] * 2, [0, 0]), "positive total"),
    (lambda: rng.randn((7, 2), _blocks()), "7 leading rows .* multiple of their total 8"),
    (lambda: rng.randn((), _blocks()), "^a draw of one number cannot be split into blocks of rows: BlockGenerators "
                                        "needs a draw with a leading batch dim$"),
    (lambda: rng.multinomial(torch.ones(8, 2, 3), 1, True, _blocks()), "\\[R, N\\], got \\(8, 2, 3\\)"),
    (lambda: _blocks().select(torch.tensor([3, 1]), 8), "ascending"),
    (lambda: _blocks().select(torch.tensor([1, 1]), 8), "distinct"),
    (lambda: _blocks().select(torch.tensor([1, 8]), 8), "within the batch's 8 rows"),
    (lambda: _blocks().select(torch.tensor([0, 2, 1]), 8), "ascending"),
    (lambda: _blocks().select(torch.tensor([-1, 2, 3]), 8), "within the batch's 8 rows"),
    (lambda: _blocks().select(torch.tensor([1, 3, 8]), 8), "within the batch's 8 rows"),
    (lambda: rng.randn((8, 2), _blocks(), dim=1), "dim must be 0 .* or -1"),
    (lambda: _blocks().set_state([torch.Generator().get_state()]), "expected 2 generator states, got 1"),
])
def test_bad_blocks_raise_naming_the_value(bad, message):
    with pytest.raises((ValueError, TypeError), match=message):
        bad()


def test_clone_and_seeding_give_independent_generators():
    blocks = _blocks()
    copy = rng.copy_generator(blocks)
    assert torch.equal(rng.randn((8, 3), blocks), rng.randn((8, 3), copy))
    assert copy.generators[0] is not blocks.generators[0]
    copy.set_state(_blocks().get_state())
    assert torch.equal(rng.randn((8, 3), copy), rng.randn((8, 3), _blocks()))
    one = rng.seeded(blocks, 5)  # an env re-seeded after blocks: one stream again
    assert isinstance(one, torch.Generator)
    assert torch.equal(one.get_state(), torch.Generator().manual_seed(5).get_state())


def test_generators_on_two_devices_are_refused_naming_them():
    with pytest.raises(ValueError, match=r"^the generators of BlockGenerators must share one device, "
                                         r"got \['cpu', 'cuda:0'\]$"):
        BlockGenerators([torch.Generator(), CudaLabelled(0)], [1, 1])
    assert BlockGenerators([torch.Generator(), torch.Generator()], [1, 1]).device == torch.device("cpu")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rows_last_draws_keep_the_dtype_and_every_lead_dim(dtype):
    # three dims, rows last: each block's columns are one [2, 3, n] draw of its own, in the dtype asked
    x = rng.randn((2, 3, 8), _blocks(), dtype=dtype, dim=-1)
    assert x.dtype == dtype and x.shape == (2, 3, 8)
    for k in range(2):
        assert torch.equal(x[..., _rows(k)], torch.randn((2, 3, SIZES[k]), generator=_alone(k), dtype=dtype))
    # no rows at all: an empty draw of the shape and dtype asked, nothing drawn
    blocks = _blocks()
    empty = rng.randn((2, 0), blocks, dtype=dtype, dim=-1)
    assert empty.shape == (2, 0) and empty.dtype == dtype
    assert torch.equal(blocks.generators[0].get_state(), _alone(0).get_state())


def test_seeding_with_no_seed_takes_one_int64_draw_of_the_global_generator():
    torch.manual_seed(3)
    expected = int(torch.empty((), dtype=torch.int64).random_().item())
    torch.manual_seed(3)
    assert rng.seeded(torch.Generator(), None).initial_seed() == expected
    torch.manual_seed(3)
    assert rng.seeded(_blocks(), None).initial_seed() == expected


# -- the filter ----------------------------------------------------------------------------------------------
def _forced(state: FilterState, log_weights: Tensor) -> FilterState:
    return FilterState(state.particles, log_weights, state.log_evidence, state.collapses)


@pytest.mark.parametrize("per_env", [None, 3])
@pytest.mark.parametrize("scheme", resampling.SCHEMES)
def test_filter_blocks_equal_each_block_alone(random_walk, simulate, scheme, per_env):
    """Two blocks of 5 and 3 envs through init, steps and a reset of some rows. The steps mix what a batch may
    hold: rows that resample beside rows that do not (block 0), a block all of whose rows resample (block 1,
    which alone takes the every-row path), and a row whose reading collapses it (the careful path for the
    whole batch, the fast path for block 1 alone)."""
    model = random_walk()
    inner = () if per_env is None else (per_env,)
    if per_env:
        model = StateSpaceModel(model.prior, model.dynamics, model.observation, batch_shape=inner)
    pf = ParticleFilter(model, 32, resampling=scheme)
    envs, steps = sum(SIZES), 5
    obs = simulate(steps, envs * (per_env or 1), torch.Generator().manual_seed(3))[1].reshape(steps, envs, *inner, 2)
    obs[3, 1] = torch.tensor([50.0, -50.0])  # far outside every particle: env 1 (block 0) collapses at step 3
    degenerate = torch.full((32,), -80.0)
    degenerate[0] = 0.0
    forced = torch.full((envs, *inner, 32), -math.log(32))
    forced[[0, 2, 5, 6, 7]] = degenerate - torch.logsumexp(degenerate, -1)  # envs 0, 2 and all of block 1
    reset = torch.zeros(envs, *inner, dtype=torch.bool)
    reset[[1, 6]] = True

    @torch.no_grad()
    def run(rows, generator):
        n = envs if rows == slice(None) else rows.stop - rows.start
        state = pf.init((n, *inner), observation=obs[0, rows], generator=generator)
        states = []
        for t in range(1, steps):
            if t == 1:
                state = _forced(state, forced[rows])
            if t == 2:
                state = pf.reset(state, reset[rows], observation=obs[t, rows], generator=generator)
            state = pf.step(state, obs[t, rows], generator=generator)
            states.append(state)
        return states

    together = run(slice(None), _blocks())
    assert together[2].collapses[1].min() >= 1 and together[2].collapses[[0, 5]].max() == 0
    for k in range(len(SEEDS)):
        for a, b in zip(together, run(_rows(k), _alone(k))):
            for x, y in zip((*a, a.weights, a.ess), (*b, b.weights, b.ess)):
                assert torch.equal(x[_rows(k)], y)


# -- the transform and the envs --------------------------------------------------------------------------------
def test_transform_partial_reset_draws_each_blocks_rows_from_its_generator():
    """TorchRL's ``maybe_reset`` gives the transform the ``_reset`` mask without the filter state: the fresh
    clouds of the masked rows of each block come from that block's generator, as for that block alone."""
    def fresh(batch, mask, generator, obs):
        env = TransformedEnv(GridNavEnv(batch_size=[batch], seed=0), ParticleFilterTransform(num_particles=16))
        env.transform.generator = generator
        td = env.base_env.reset()
        td["observation"] = obs
        out = env.transform._reset(TensorDict({"_reset": mask.unsqueeze(-1)}, [batch]), td)
        return out["pf", "_particles"][mask]

    obs = torch.randn(8, 2, generator=torch.Generator().manual_seed(4)) + 2.8
    mask = torch.tensor([False, True, False, True, False, False, True, False])
    together = fresh(8, mask, _blocks(offset=1), obs)
    alone = [fresh(SIZES[k], mask[_rows(k)], _alone(k, 1), obs[_rows(k)]) for k in range(2)]
    assert torch.equal(together, torch.cat(alone))
    assert fresh(8, torch.zeros(8, dtype=torch.bool), _blocks(offset=1), obs).numel() == 0  # a mask of no rows


@pytest.mark.parametrize("obs_model", ["radar", "cartesian"])
def test_grid_env_blocks_draw_each_blocks_start_and_noise(obs_model):
    def rollout(batch, generator):
        env = GridNavEnv(batch_size=[batch], obs_model=obs_model)
        env.generator = generator
        td = env.reset()
        out = [td["true_state"]]
        for t in range(6):
            td["action"] = torch.full((batch,), 5 * t % 24)
            td = env.step(td)["next"]
            out.append(td["observation"])
        return torch.stack(out)

    together = rollout(8, _blocks())
    for k in range(2):
        assert torch.equal(together[:, _rows(k)], rollout(SIZES[k], _alone(k)))


def test_transform_state_dict_keeps_the_blocks():
    t = ParticleFilterTransform(num_particles=16)
    t.generator = _blocks()
    state = t.state_dict()
    other = ParticleFilterTransform(num_particles=16)
    other.load_state_dict(state)
    assert other.generator.sizes == list(SIZES)
    assert torch.equal(rng.randn((8, 2), other.generator), rng.randn((8, 2), t.generator))
    copy = t.clone()
    assert torch.equal(rng.randn((8, 2), copy.generator), rng.randn((8, 2), t.generator))


@pytest.mark.parametrize("angle_noise, distance_noise", [(20.0, 0.0), (0.0, 50.0), (20.0, 50.0)])
def test_car_env_blocks_draw_each_blocks_noise_and_set_seed_gives_one_stream(angle_noise, distance_noise):
    def rollout(batch, generator):
        env = CarEnv(batch_size=[batch], angle_noise=angle_noise, distance_noise=distance_noise)
        env.generator = generator
        td, out = env.reset(), []
        for t in range(5):
            td["action"] = torch.full((batch,), t % 4)
            td = env.step(td)["next"]
            out.append(td["observation"])
        return torch.stack(out), env

    together, env = rollout(8, _blocks())
    for k in range(2):
        assert torch.equal(together[:, _rows(k)], rollout(SIZES[k], _alone(k))[0])
    env.set_seed(3)
    assert isinstance(env.generator, torch.Generator)
