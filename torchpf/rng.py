"""Random draws for a batch whose blocks of rows each have their own generator.

A ``torch.Generator`` gives a whole batch one stream of random numbers, so what one row draws depends on how
many rows come before it. :class:`BlockGenerators` gives each block of consecutive rows a generator of its
own: with ``BlockGenerators([g0, g1], [3, 2])`` rows 0-2 draw from ``g0`` and rows 3-4 from ``g1``, exactly
what an env of 3 rows with ``g0`` and one of 2 rows with ``g1`` draw alone. Independent experiments (the
seeds of a study) can then share one batched env and filter and each still get its own run's draws.

A ``BlockGenerators`` goes wherever a ``generator=`` goes in torchpf (the filter, its models and resampling
schemes, the transforms' ``generator`` attribute) and into ``envs.car.CarEnv.generator``. Every draw there
goes through :func:`randn`, :func:`rand` and :func:`multinomial`, which take a ``torch.Generator`` (or
``None``) as torch does, or a ``BlockGenerators``. The blocks split a draw's leading dim: a draw of ``R``
leading rows for blocks of ``sizes`` rows gives block ``k`` the ``sizes[k] * R / sum(sizes)`` rows in
order (``R`` must be a multiple of ``sum(sizes)``: a filter batch ``[B, M]`` of ``M`` filters per env splits
as its ``B`` envs do). Each block is one call of torch's own draw with that block's rows, the call an env of
that block alone makes; the calls go one block after another (torch has no batched generators), so the cost
is one draw per block, not one per row.

Draws for some rows only (the rows that resample, or that reset) take :meth:`BlockGenerators.select` of those
flat rows, which counts how many of them fall in each block. A block stays exact as long as what is drawn for
it does not depend on the other blocks: ``GridNavEnv`` and ``CarEnv`` draw readings for every row on any
reset, so a partial reset of some rows of one block draws for the others too (the filter transforms draw
only for the reset rows).

Example::

    >>> import torch
    >>> from torchpf.rng import BlockGenerators, randn
    >>> blocks = BlockGenerators([torch.Generator().manual_seed(s) for s in (1, 2)], [3, 2])
    >>> x = randn((5, 4), blocks)
    >>> torch.equal(x[3:], torch.randn((2, 4), generator=torch.Generator().manual_seed(2)))
    True
"""

from __future__ import annotations

import operator
from collections.abc import Sequence

import torch
from torch import Tensor


class BlockGenerators:
    """One ``torch.Generator`` per block of ``sizes[k]`` consecutive rows of a batch (see the module docstring).

    ``generators`` all live on one device. The generators are used, not copied: drawing through a
    ``BlockGenerators`` advances them as drawing alone would.
    """

    def __init__(self, generators: Sequence[torch.Generator], sizes: Sequence[int]):
        generators, sizes = list(generators), list(sizes)
        if not generators:
            raise ValueError("BlockGenerators needs at least one generator, got none")
        if len(sizes) != len(generators):
            raise ValueError(f"BlockGenerators needs one size per generator, got {len(sizes)} sizes for "
                             f"{len(generators)} generators")
        for g in generators:
            if not isinstance(g, torch.Generator):
                raise TypeError(f"BlockGenerators takes torch.Generator objects, got {type(g).__name__}")
        try:
            sizes = [operator.index(s) for s in sizes]
        except TypeError:
            raise ValueError(f"block sizes must be ints, got {sizes!r}") from None
        if any(s < 0 for s in sizes) or sum(sizes) == 0:
            raise ValueError(f"block sizes must be >= 0 with a positive total, got {sizes}")
        devices = {str(g.device) for g in generators}
        if len(devices) > 1:
            raise ValueError(f"the generators of BlockGenerators must share one device, got {sorted(devices)}")
        self.generators, self.sizes = generators, sizes

    @property
    def device(self) -> torch.device:
        return self.generators[0].device

    def __repr__(self) -> str:
        return f"BlockGenerators({len(self.generators)} generators on {self.device}, sizes={self.sizes})"

    def _factor(self, rows: int) -> int:
        total = sum(self.sizes)
        if rows % total:
            raise ValueError(f"a draw of {rows} leading rows does not split into blocks of {self.sizes} rows "
                             f"(it must be a multiple of their total {total})")
        return rows // total

    def blocks(self, rows: int) -> list[tuple[torch.Generator, int]]:
        """``(generator, its rows)`` per block for a draw of ``rows`` leading rows."""
        factor = self._factor(rows)
        return [(g, s * factor) for g, s in zip(self.generators, self.sizes)]

    def select(self, rows: Tensor, total_rows: int) -> BlockGenerators:
        """The blocks of a draw for the flat ``rows`` (sorted indices) of a batch of ``total_rows`` rows (its
        leading dims flattened): block ``k`` gets as many rows as ``rows`` holds in block ``k``."""
        rows = rows.reshape(-1)
        factor = self._factor(total_rows)
        if rows.numel() == 0:  # nothing is drawn
            return self
        if bool((rows[1:] <= rows[:-1]).any() | (rows[0] < 0) | (rows[-1] >= total_rows)):
            raise ValueError(f"BlockGenerators.select needs distinct rows in ascending order (as nonzero() gives "
                             f"them) within the batch's {total_rows} rows")
        ends = torch.tensor(self.sizes, device=rows.device).cumsum(0) * factor
        counts = torch.bincount(torch.bucketize(rows, ends, right=True), minlength=len(self.sizes))
        return BlockGenerators(self.generators, counts.tolist())  # rows < total_rows: no count past the last block

    def get_state(self) -> list[Tensor]:
        """Each generator's state (``torch.Generator.get_state``), in block order."""
        return [g.get_state() for g in self.generators]

    def set_state(self, states: Sequence[Tensor]) -> None:
        if len(states) != len(self.generators):
            raise ValueError(f"expected {len(self.generators)} generator states, got {len(states)}")
        for g, s in zip(self.generators, states):
            g.set_state(s)

    def clone(self) -> BlockGenerators:
        """Independent generators in the same states, with the same blocks."""
        return BlockGenerators([copy_generator(g) for g in self.generators], self.sizes)


def copy_generator(generator: torch.Generator | BlockGenerators | None):
    """A generator in the same state that draws independently of ``generator`` (``None`` stays ``None``)."""
    if generator is None:
        return None
    if isinstance(generator, BlockGenerators):
        return generator.clone()
    copy = torch.Generator(device=generator.device)
    copy.set_state(generator.get_state())
    return copy


def seeded(generator: torch.Generator | BlockGenerators, seed: int | None) -> torch.Generator:
    """``generator`` seeded with ``seed`` (``None``: one draw of torch's global RNG); a
    :class:`BlockGenerators` gives way to one new ``torch.Generator`` on its device (one stream again)."""
    if seed is None:
        seed = int(torch.empty((), dtype=torch.int64).random_().item())
    if isinstance(generator, BlockGenerators):
        generator = torch.Generator(device=generator.device)
    return generator.manual_seed(int(seed))


def select(generator, rows: Tensor, total_rows: int):
    """The generator for a draw of the flat ``rows`` of a batch of ``total_rows`` rows: ``generator`` itself
    unless it is a :class:`BlockGenerators` (then :meth:`BlockGenerators.select`)."""
    if isinstance(generator, BlockGenerators):
        return generator.select(rows, total_rows)
    return generator


def _row_slices(generator: BlockGenerators, rows: int):
    """``(slice of the leading rows, generator)`` of each block that has rows, in order."""
    start = 0
    for g, n in generator.blocks(rows):
        if n:
            yield slice(start, start + n), g
        start += n


def _by_block(out: Tensor, generator: BlockGenerators, fill) -> Tensor:
    if out.dim() == 0:
        raise ValueError("a draw of one number cannot be split into blocks of rows: BlockGenerators needs "
                         "a draw with a leading batch dim")
    for rows, g in _row_slices(generator, out.shape[0]):
        fill(out[rows], g)
    return out


def randn(shape: Sequence[int], generator=None, *, device=None, dtype=None, dim: int = 0) -> Tensor:
    """``torch.randn(shape, generator=generator)``; with a :class:`BlockGenerators`, each block's rows from its own
    generator. The rows are the leading dim, or ``dim=-1``: the last (each block's columns drawn as one
    ``[..., rows]`` draw of their own, as for a state stored row-last)."""
    if not isinstance(generator, BlockGenerators):
        return torch.randn(shape, generator=generator, device=device, dtype=dtype)
    if dim == -1:
        *lead, rows = shape
        parts = [torch.randn((*lead, n), generator=g, device=device, dtype=dtype)
                 for g, n in generator.blocks(rows) if n]
        return torch.cat(parts, -1) if parts else torch.empty(shape, device=device, dtype=dtype)
    if dim != 0:
        raise ValueError(f"dim must be 0 (rows first) or -1 (rows last), got {dim!r}")
    out = torch.empty(shape, device=device, dtype=dtype)
    return _by_block(out, generator, lambda rows, g: rows.normal_(generator=g))


def rand(shape: Sequence[int], generator=None, *, device=None, dtype=None) -> Tensor:
    """``torch.rand(shape, generator=generator)``; blocks as in :func:`randn`."""
    if not isinstance(generator, BlockGenerators):
        return torch.rand(shape, generator=generator, device=device, dtype=dtype)
    out = torch.empty(shape, device=device, dtype=dtype)
    return _by_block(out, generator, lambda rows, g: rows.uniform_(generator=g))


def multinomial(probs: Tensor, num_samples: int, replacement: bool = False, generator=None) -> Tensor:
    """``torch.multinomial`` of the rows of ``probs [R, N]``; blocks as in :func:`randn` (``R`` rows)."""
    if not isinstance(generator, BlockGenerators):
        return torch.multinomial(probs, num_samples, replacement=replacement, generator=generator)
    if probs.dim() != 2:
        raise ValueError(f"multinomial with BlockGenerators needs probs of shape [R, N], got {tuple(probs.shape)}")
    out = torch.empty((probs.shape[0], num_samples), dtype=torch.long, device=probs.device)
    for rows, g in _row_slices(generator, probs.shape[0]):
        torch.multinomial(probs[rows], num_samples, replacement=replacement, generator=g, out=out[rows])
    return out
