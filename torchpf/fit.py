"""Fit a model's noise scales by gradient ascent on the particle filter's log-evidence.

The filter runs with the stop-gradient resampling estimator (Scibior & Wood 2021), whose gradient
of ``log Z_hat`` is unbiased and converges to the exact one (the Kalman filter's, in the
linear-Gaussian case) as N grows. Any learnable ``nn.Parameter`` of the model is fitted: make a
scale learnable with ``learnable=True`` in :mod:`torchpf.models`.

Example: learn the radar's noise from a recorded sequence::

    obs = RangeBearingObservation(0.2, 0.2, learnable=True)   # a wrong initial guess
    model = StateSpaceModel(prior, dynamics, obs)
    history = fit_noise(model, observations, controls, num_particles=256, iterations=200)
    obs.scale()  # close to the true (range, bearing) sigmas

Online, inside a TorchRL env: ``ParticleFilterTransform(model, fit_noise=OnlineNoiseFit())`` fits the
sensor's scales from the readings it filters, one evidence-gradient step every few filter steps (see
:class:`OnlineNoiseFit`; :func:`learnable_observation` makes a model's sensor scales learnable from a guess).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from torchpf.filter import ParticleFilter
from torchpf.models import _LogScale


def fit_noise(model: nn.Module, observations: Tensor, controls: Tensor | None = None, *,
              num_particles: int = 256, iterations: int = 200, lr: float = 0.05,
              resampling: str = "systematic", generator: torch.Generator | None = None,
              verbose: bool = False) -> list[float]:
    """Maximise the mean per-step log-evidence of ``observations [T, *B, Z]`` over the model's
    learnable parameters with Adam. Returns the per-iteration mean log-evidence per step.

    Raises ``ValueError`` if the model has no learnable parameter or the evidence becomes NaN.
    """
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise ValueError("model has no learnable parameter: build its noise scales with learnable=True")
    if observations.dim() < 2:
        raise ValueError(f"observations must be [T, *B, Z], got shape {tuple(observations.shape)}")
    if iterations <= 0:
        raise ValueError(f"iterations must be positive, got {iterations!r}")
    pf = ParticleFilter(model, num_particles=num_particles, resampling=resampling, gradient="stop_gradient")
    opt = torch.optim.Adam(params, lr=lr)
    steps = observations.shape[0]
    history = []
    for it in range(iterations):
        opt.zero_grad()
        _, state = pf.run(observations, controls, generator=generator)
        objective = state.log_evidence.mean() / steps
        if not torch.isfinite(objective):
            raise ValueError(f"log-evidence became {objective.item()} at iteration {it}: the data are "
                             "impossible under the current parameters (check units and the prior)")
        (-objective).backward()
        opt.step()
        history.append(objective.item())
        if verbose and (it % max(1, iterations // 10) == 0 or it == iterations - 1):
            print(f"fit {it + 1}/{iterations}: log-evidence per step {history[-1]:.4f}")
    return history


class OnlineNoiseFit(nn.Module):
    """Fit a filter's noise scales online, from the readings it filters: the settings and the running state
    of ``ParticleFilterTransform(fit_noise=OnlineNoiseFit(...))``.

    At every filter step, for every row, the gradient of the step's log-evidence increment
    ``log p(z_t | z_<t)`` with respect to the model's learnable parameters is taken with the cloud it was
    predicted from held fixed. By Fisher's identity it is the posterior-weighted score of the reading,
    ``sum_i w_i grad log p(z_t | s_i)``, so it costs one extra evaluation of the likelihood and its
    backward pass, and the filter's own step (its draws, its outputs) is untouched. The gradients of
    ``every`` steps are averaged over rows and steps, and one Adam step of learning rate ``lr`` ascends
    them. A row's increments never cross its resets: each step's increment is that of the row's own
    episode (a fresh cloud after a reset), so partial resets need no care.

    What it fits: the learnable parameters (``learnable=True`` scales of :mod:`torchpf.models`) that the
    observation likelihood depends on, i.e. the sensor's noise. A learnable process or prior scale gets no
    gradient from a reading given its predicted cloud and is left as it is (fit it offline with
    :func:`fit_noise`). The model must be given to the transform (``model=``) with such scales: a model
    found from the env has fixed scales.

    Readable: :attr:`scales` (``{name: sigma}``), :attr:`updates` (optimiser steps taken), :attr:`skipped`;
    the transform writes the scales each step used under ``(prefix, "noise_scales")`` ``[*B, P]`` (every
    row the same values, the learnable scales concatenated in ``model.named_modules()`` order). The
    optimiser's state, the partial sums since the last step and the counters are in ``state_dict()``
    (with the scales themselves in the model's): a run restored from it goes on exactly where it stopped.

    NaN: rows whose step collapsed (no particle could explain the reading, a NaN reading or control) add
    nothing. A step whose gradient is NaN or infinite anyway adds nothing and counts one in
    :attr:`skipped`; it never reaches the scales.

    Args:
        every: filter steps per optimiser step, a positive int.
        lr: Adam's learning rate on the log-scales, a finite float > 0 (0.02 moves a scale by about 2 %
            per optimiser step at most).
        betas: Adam's ``(beta1, beta2)``, each in ``[0, 1)``.

    Example::

        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from envs.grid import GridNavEnv
        >>> from torchpf import OnlineNoiseFit, ParticleFilterTransform
        >>> from torchpf.fit import learnable_observation
        >>> grid = GridNavEnv(batch_size=[16], seed=0)
        >>> model = learnable_observation(grid.state_space_model(), guess=2.0)  # twice the true sigmas
        >>> pf = ParticleFilterTransform(model, num_particles=100, seed=1, fit_noise=OnlineNoiseFit(every=5))
        >>> env = TransformedEnv(grid, pf)
        >>> td = env.rollout(20, break_when_any_done=False)
        >>> pf.fit_noise.updates, td["next", "pf", "noise_scales"].shape
        (4, torch.Size([16, 20, 2]))
    """

    def __init__(self, every: int = 10, lr: float = 0.02, betas: tuple[float, float] = (0.9, 0.999)):
        super().__init__()
        if isinstance(every, bool) or not isinstance(every, int) or every <= 0:
            raise ValueError(f"every must be a positive int, got {every!r}")
        if isinstance(lr, bool) or not isinstance(lr, (int, float)) or not math.isfinite(lr) or lr <= 0:
            raise ValueError(f"lr must be a finite number > 0, got {lr!r}")
        if (not isinstance(betas, (tuple, list)) or len(betas) != 2
                or not all(isinstance(b, (int, float)) and not isinstance(b, bool) and 0 <= b < 1 for b in betas)):
            raise ValueError(f"betas must be two numbers in [0, 1), got {betas!r}")
        self.every, self.lr, self.betas = every, float(lr), (float(betas[0]), float(betas[1]))
        self.updates = 0  # optimiser steps taken
        self.skipped = 0  # filter steps whose gradient was not finite
        self._pending = 0  # filter steps accumulated since the last optimiser step
        self._count = 0  # rows accumulated since the last optimiser step
        self._sums: list[Tensor | None] = []
        self.__dict__["_bound"] = None  # (model, params, optimiser), see _bind
        self.__dict__["_loaded"] = None  # optimiser state restored before the model was known

    # -- the model's parameters ------------------------------------------------------------------
    def _bind(self, model: nn.Module) -> tuple[list[nn.Parameter], torch.optim.Optimizer]:
        bound = self.__dict__["_bound"]
        if bound is not None and bound[0] is model:
            return bound[1], bound[2]
        params = [p for p in model.parameters() if p.requires_grad]
        if not params:
            raise ValueError("fit_noise: the model has no learnable parameter; pass the transform model= with "
                             "learnable=True noise scales (e.g. torchpf.fit.learnable_observation(model))")
        opt = torch.optim.Adam(params, lr=self.lr, betas=self.betas)
        loaded = self.__dict__["_loaded"] if bound is None else bound[2].state_dict()  # a new model: carry on
        if loaded is not None:
            opt.load_state_dict(loaded)
            self.__dict__["_loaded"] = None
        if len(self._sums) != len(params):
            self._sums = [None] * len(params)
        self.__dict__["_bound"] = (model, params, opt)
        return params, opt

    def check(self, model: nn.Module) -> None:
        """``ValueError`` unless ``model`` has a learnable parameter to fit."""
        self._bind(model)

    def scales(self, model: nn.Module) -> dict[str, Tensor]:
        """``{module name: sigma}`` of the model's learnable scales (detached copies)."""
        return {name: sub().detach().clone() for name, sub in model.named_modules()
                if isinstance(sub, _LogScale) and sub.log.requires_grad}

    def scale_vector(self, model: nn.Module) -> Tensor:
        """The learnable scales concatenated ``[P]`` (the ``noise_scales`` the transform writes)."""
        values = [s.reshape(-1) for s in self.scales(model).values()]
        return torch.cat(values) if values else torch.zeros(0)

    # -- one filter step -------------------------------------------------------------------------
    def update(self, model: nn.Module, before, after, observation: Tensor) -> None:
        """Accumulate the evidence gradient of the step ``before -> after`` (:class:`FilterState` s of
        ``[*F]`` filters) that weighted ``observation [*F, Z]``; take an optimiser step every ``every``."""
        params, opt = self._bind(model)
        ok = after.collapses == before.collapses  # [*F]: the rows that weighted their reading
        weights = after.log_weights.detach().exp() * ok.unsqueeze(-1).to(after.log_weights.dtype)
        safe = torch.where(torch.isfinite(observation), observation, torch.zeros_like(observation)).detach()
        with torch.enable_grad():
            ll = model.log_likelihood(safe.to(after.particles.dtype), after.particles.detach())
            grads = torch.autograd.grad((weights * ll).sum(), params, allow_unused=True)
        if all(g is None or bool(torch.isfinite(g).all()) for g in grads):
            self._sums = [s if g is None else (g if s is None else s + g) for s, g in zip(self._sums, grads)]
            self._count += int(ok.sum())
        else:
            self.skipped += 1
        self._pending += 1
        if self._pending >= self.every:
            self._step(params, opt)

    def _step(self, params: list[nn.Parameter], opt: torch.optim.Optimizer) -> None:
        if self._count > 0 and any(s is not None for s in self._sums):
            for p, s in zip(params, self._sums):
                p.grad = None if s is None else -s / self._count  # ascend the mean per-row increment
            opt.step()
            opt.zero_grad(set_to_none=True)
            self.updates += 1
        self._sums, self._pending, self._count = [None] * len(params), 0, 0

    # -- state_dict --------------------------------------------------------------------------------
    def get_extra_state(self) -> dict:
        bound, loaded = self.__dict__["_bound"], self.__dict__["_loaded"]
        return {"updates": self.updates, "skipped": self.skipped, "pending": self._pending, "count": self._count,
                "sums": [None if s is None else s.detach().clone() for s in self._sums],
                "optimizer": bound[2].state_dict() if bound is not None else loaded}

    def set_extra_state(self, state: dict) -> None:
        self.updates, self.skipped = int(state["updates"]), int(state["skipped"])
        self._pending, self._count = int(state["pending"]), int(state["count"])
        self._sums = list(state["sums"])
        bound = self.__dict__["_bound"]
        if bound is not None and state["optimizer"] is not None:
            bound[2].load_state_dict(state["optimizer"])
        else:
            self.__dict__["_loaded"] = state["optimizer"]

    def extra_repr(self) -> str:
        return f"every={self.every}, lr={self.lr}, betas={self.betas}"


def learnable_observation(model: nn.Module, guess: float = 1.0) -> nn.Module:
    """``model`` with its observation noise scales made learnable and multiplied by ``guess`` (in place;
    returns it): the starting point of an online fit for a sensor whose noise is not known."""
    if isinstance(guess, bool) or not isinstance(guess, (int, float)) or not math.isfinite(guess) or guess <= 0:
        raise ValueError(f"guess must be a finite number > 0, got {guess!r}")
    scales = [m for m in model.observation.modules() if isinstance(m, _LogScale)]
    if not scales:
        raise ValueError(f"{type(model.observation).__name__} has no noise scale to make learnable")
    for sub in scales:
        log = sub.log.detach() + math.log(guess)
        del sub.log
        sub.log = nn.Parameter(log)
    return model
