"""A CPU generator that reports a GPU device: the device checks of generators, tested without a GPU."""

from __future__ import annotations

import torch


class CudaLabelled(torch.Generator):
    """``torch.Generator`` on the CPU whose ``device`` says ``cuda:<index>``."""

    def __new__(cls, index: int = 0):
        gen = super().__new__(cls)
        gen._index = index
        return gen

    def __init__(self, index: int = 0):
        super().__init__()

    @property
    def device(self):
        return torch.device("cuda", self._index)
