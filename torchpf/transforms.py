"""TorchRL transforms that put a filter between an env's noisy sensor and the agent (SPEC "torchpf").

``TransformedEnv(env, ParticleFilterTransform())`` keeps one particle cloud per env (per row of any
batch shape, ``SerialEnv``/``ParallelEnv`` included), reads the action taken at each step, updates
the cloud with the new reading, and writes the estimate under ``observation`` (the raw value moves
to ``measurement``). :class:`KalmanFilterTransform` does the same with the exact Kalman filter
(extended Kalman for the radar model), so every experiment can compare none / kf / pf.

The transforms are thin adapters: the maths is in :mod:`torchpf.filter` and :mod:`torchpf.kalman`,
what is filtered in the env's :meth:`state_space_model` (found automatically when ``model=None``).
The model's hooks say which key the likelihood reads (``model.measurement``), how an action becomes
a control (``model.control``), and what to write (``model.output``).

Filter state lives in the tensordict, not in the module (an evaluation rollout on the same
transform cannot clobber a collector's state), registered in the observation and state specs:
the cloud under ``("pf", "_particles")``/``("pf", "_log_weights")`` (keys starting with ``_`` are
dropped by TorchRL collectors, so clouds never reach replay buffers), the diagnostics
``("pf", "ess")``, ``("pf", "log_evidence")``, ``("pf", "collapses")``. On a partial reset (the
``_reset`` mask) only the reset rows get a fresh cloud (drawn for those rows alone); every other
row's state is left unchanged.

Seeding: ``TransformedEnv.set_seed`` seeds only the base env; seed the filter's own generator
with ``seed=`` or :meth:`set_seed`.

Example::

    >>> from torchrl.envs import TransformedEnv
    >>> from envs.grid import GridNavEnv
    >>> from torchpf import ParticleFilterTransform
    >>> env = TransformedEnv(GridNavEnv(batch_size=[8]), ParticleFilterTransform(num_particles=200, seed=0))
    >>> td = env.rollout(50, break_when_any_done=False)
    >>> td["next", "observation"].shape, td["next", "pf", "ess"].shape
    (torch.Size([8, 50, 2]), torch.Size([8, 50]))
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase, Transform, TransformedEnv
from torchrl.envs.batched_envs import BatchedEnvBase

from torchpf.filter import FilterState, ParticleFilter
from torchpf.kalman import KalmanFilter, KalmanState


def find_state_space_model(env: EnvBase):
    """The ``state_space_model()`` of ``env``, looking through transformed and batched envs.

    ``SerialEnv``/``ParallelEnv`` sub-envs come from one constructor: the model of the first is used.
    Raises ``ValueError`` when no model can be found.
    """
    seen = env
    while seen is not None:
        if isinstance(seen, TransformedEnv):
            seen = seen.base_env
        elif isinstance(seen, BatchedEnvBase):
            fns, kwargs = seen.create_env_fn, seen.create_env_kwargs
            make = fns[0] if isinstance(fns, (list, tuple)) else fns
            kw = kwargs[0] if isinstance(kwargs, (list, tuple)) else (kwargs or {})
            sub = make(**kw)
            try:
                return find_state_space_model(sub)
            finally:
                sub.close()
        elif callable(getattr(type(seen), "state_space_model", None)):  # class lookup: no __getattr__ proxying
            return seen.state_space_model()
        else:
            break
    raise ValueError(f"cannot find a state-space model on {type(env).__name__}: it has no "
                     "state_space_model() method; pass model= (a torchpf.models.StateSpaceModel)")


DEFAULT_NUM_PARTICLES = 500  # the paper's grid filter; models may carry their own count


class _FilterTransform(Transform):
    """Shared machinery: spec registration, state (un)packing, reset and step. Subclasses say which
    filter to build and how its state tuple is laid out."""

    invertible = False
    state_class: type[NamedTuple]
    # state fields kept private (dropped by collectors) vs. public diagnostics
    private_fields: tuple[str, ...]

    def __init__(self, model=None, *, out_key="observation", measurement_key="measurement",
                 prefix: str = "pf", seed: int | None = None):
        super().__init__(in_keys=[], out_keys=[])
        if not isinstance(out_key, (str, tuple)) or not isinstance(measurement_key, (str, tuple)):
            raise ValueError(f"out_key and measurement_key must be tensordict keys, got {out_key!r}, "
                             f"{measurement_key!r}")
        if out_key == measurement_key:
            raise ValueError(f"out_key and measurement_key must differ, both are {out_key!r}")
        self._model = model
        self._filter = None
        self.out_key = out_key
        self.measurement_key = measurement_key
        self.prefix = prefix
        self._seed = seed
        self.generator: torch.Generator | None = None

    # -- set-up ----------------------------------------------------------------------------------
    def _build_filter(self, model):
        raise NotImplementedError

    @property
    def filter(self):
        """The underlying :class:`ParticleFilter` or :class:`KalmanFilter` (built on first use)."""
        if self._filter is None:
            model = self._model
            if model is None:
                if self.parent is None:
                    raise ValueError(f"{type(self).__name__} has no model: append it to an env with "
                                     "state_space_model(), or pass model=")
                model = find_state_space_model(self.parent)
            device = self.parent.device if self.parent is not None and self.parent.device is not None else None
            if device is not None:
                model = model.to(device)
            self._model = model
            self._filter = self._build_filter(model)
        return self._filter

    @property
    def model(self):
        return self.filter.model

    def set_seed(self, seed: int) -> None:
        """Seed the filter's own random generator (``TransformedEnv.set_seed`` does not reach it)."""
        self._seed = int(seed)
        self.generator = None

    def _gen(self, device) -> torch.Generator:
        if self.generator is None or self.generator.device != torch.device(device):
            self.generator = torch.Generator(device=device)
            if self._seed is None:
                self.generator.seed()
            else:
                self.generator.manual_seed(self._seed)
        return self.generator

    def _key(self, field: str):
        name = f"_{field}" if field in self.private_fields else field
        return (self.prefix, name)

    def _state_specs(self, batch_shape: torch.Size, device, dtype) -> dict[str, tuple[tuple, torch.dtype]]:
        raise NotImplementedError

    def _diagnostics(self, state) -> dict[str, Tensor]:
        return {}

    # -- specs -----------------------------------------------------------------------------------
    def _add_specs(self, spec: Composite, with_outputs: bool) -> Composite:
        model = self.model
        batch_shape = torch.Size(spec.shape) + model.batch_shape
        device = spec.device
        dtype = torch.get_default_dtype()
        for field, (shape, dt) in self._state_specs(batch_shape, device, dtype).items():
            spec[self._key(field)] = Unbounded(shape=(*batch_shape, *shape), dtype=dt, device=device)
        if with_outputs:
            for name in self._diagnostic_names():
                spec[(self.prefix, name)] = Unbounded(shape=batch_shape, dtype=dtype, device=device)
        return spec

    def _diagnostic_names(self) -> tuple[str, ...]:
        return ()

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if self.out_key in observation_spec.keys(True, True):
            observation_spec[self.measurement_key] = observation_spec[self.out_key].clone()
        else:
            raise ValueError(f"{type(self).__name__}: out_key {self.out_key!r} is not in the env's "
                             f"observation spec (keys: {list(observation_spec.keys(True, True))})")
        return self._add_specs(observation_spec, with_outputs=True)

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        if input_spec["full_state_spec"] is None:
            input_spec["full_state_spec"] = Composite(shape=input_spec.shape, device=input_spec.device)
        input_spec["full_state_spec"] = self._add_specs(input_spec["full_state_spec"], with_outputs=False)
        return input_spec

    # -- state in and out of tensordicts -----------------------------------------------------------
    def _read_state(self, tensordict: TensorDictBase):
        values = [tensordict.get(self._key(f), None) for f in self.state_class._fields]
        return None if any(v is None for v in values) else self.state_class(*values)

    def _write(self, td: TensorDictBase, state) -> TensorDictBase:
        for field, value in zip(self.state_class._fields, state):
            td.set(self._key(field), value)
        for name, value in self._diagnostics(state).items():
            td.set((self.prefix, name), value)
        raw = td.get(self.out_key)
        estimate = self.model.output(self.filter.estimate(state)).to(raw.dtype)
        td.set(self.measurement_key, raw)
        td.set(self.out_key, estimate.reshape(raw.shape))
        return td

    def _filter_batch(self, td: TensorDictBase) -> torch.Size:
        return td.batch_size + self.model.batch_shape

    # -- the hooks TorchRL calls -------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        flt = self.filter
        batch = self._filter_batch(tensordict_reset)
        observation = self.model.measurement(tensordict_reset)
        gen = self._gen(observation.device)
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        if reset is None or bool(reset.all()):
            return self._write(tensordict_reset, flt.init(batch, observation=observation, generator=gen))
        # Partial reset: fresh rows are drawn for the masked envs only. TorchRL's maybe_reset passes
        # the "_reset" mask alone (no state): the other rows then get a blank placeholder, which
        # TorchRL replaces with those rows' previous values when it merges the reset output back.
        old = self._read_state(tensordict)
        if old is None:
            old = self._blank_state(batch, observation.device)
        env_mask = reset.reshape(tensordict_reset.batch_size)
        mask = env_mask.reshape(*env_mask.shape, *([1] * len(self.model.batch_shape))).expand(batch)
        return self._write(tensordict_reset, flt.reset(old, mask, observation=observation, generator=gen))

    def _blank_state(self, batch: torch.Size, device):
        specs = self._state_specs(batch, device, torch.get_default_dtype())
        return self.state_class(*(torch.zeros(*batch, *shape, dtype=dt, device=device)
                                  for shape, dt in (specs[f] for f in self.state_class._fields)))

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        flt = self.filter
        state = self._read_state(tensordict)
        if state is None:
            raise KeyError(f"{type(self).__name__}: no filter state in the tensordict passed to step(); "
                           "call env.reset() first and pass its output on")
        observation = self.model.measurement(next_tensordict)
        control = self.model.control(tensordict)
        state = flt.step(state, observation, control, generator=self._gen(observation.device))
        return self._write(next_tensordict, state)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(f"{type(self).__name__} filters inside an env (it needs the env's "
                                  "step order); append it to a TransformedEnv")


class ParticleFilterTransform(_FilterTransform):
    """A :class:`torchpf.ParticleFilter` as a TorchRL transform.

    Args:
        model: the state-space model; ``None`` takes ``env.state_space_model()`` from the env.
        num_particles: particles per filter; ``None`` takes the model's ``num_particles`` attribute if it
            has one (the car's per-radar filter: 30), else 500 (the paper's grid filter).
        resampling, ess_threshold, gradient: as :class:`torchpf.ParticleFilter`.
        out_key: where the estimate goes (default ``"observation"``); its raw value moves to
            ``measurement_key`` (default ``"measurement"``).
        prefix: the sub-tensordict holding state and diagnostics (default ``"pf"``).
        seed: seed of the filter's own ``torch.Generator``.
        compile: forwarded to the filter (opt-in ``torch.compile``), if the filter supports it.
    """

    state_class = FilterState
    private_fields = ("particles", "log_weights")

    def __init__(self, model=None, num_particles: int | None = None, resampling: str = "systematic",
                 ess_threshold: float = 0.5, gradient: str | None = None, *, out_key="observation",
                 measurement_key="measurement", prefix: str = "pf", seed: int | None = None, **filter_kwargs):
        super().__init__(model, out_key=out_key, measurement_key=measurement_key, prefix=prefix, seed=seed)
        # validate now: bad values fail where they enter, not at the first reset
        ParticleFilter(torch.nn.Module(), num_particles=DEFAULT_NUM_PARTICLES if num_particles is None
                       else num_particles, resampling=resampling, ess_threshold=ess_threshold,
                       gradient=gradient, **filter_kwargs)
        self._num_particles = num_particles
        self.filter_kwargs = dict(resampling=resampling, ess_threshold=ess_threshold, gradient=gradient,
                                  **filter_kwargs)

    @property
    def num_particles(self) -> int:
        return self.filter.num_particles

    def _build_filter(self, model):
        n = self._num_particles
        if n is None:  # the model's own count (the car's per-radar filter: 30), else the default
            n = int(getattr(model, "num_particles", DEFAULT_NUM_PARTICLES))
        return ParticleFilter(model, num_particles=n, **self.filter_kwargs)

    def _state_specs(self, batch_shape, device, dtype):
        n, d = self.num_particles, self.model.state_dim
        return {"particles": ((n, d), dtype), "log_weights": ((n,), dtype), "log_evidence": ((), dtype),
                "collapses": ((), torch.int64)}

    def _diagnostic_names(self):
        return ("ess",)

    def _diagnostics(self, state):
        return {"ess": ParticleFilter.ess(state)}


class KalmanFilterTransform(_FilterTransform):
    """A :class:`torchpf.KalmanFilter` (EKF for a nonlinear sensor) as a TorchRL transform.

    Same keys as :class:`ParticleFilterTransform` with ``prefix="kf"``: state ``("kf", "_mean")``,
    ``("kf", "_cov")``, diagnostics ``("kf", "log_evidence")``, ``("kf", "collapses")``.
    """

    state_class = KalmanState
    private_fields = ("mean", "cov")

    def __init__(self, model=None, *, out_key="observation", measurement_key="measurement",
                 prefix: str = "kf", seed: int | None = None):
        super().__init__(model, out_key=out_key, measurement_key=measurement_key, prefix=prefix, seed=seed)

    def _build_filter(self, model):
        return KalmanFilter(model)

    def _state_specs(self, batch_shape, device, dtype):
        d = self.model.state_dim
        return {"mean": ((d,), dtype), "cov": ((d, d), dtype), "log_evidence": ((), dtype),
                "collapses": ((), torch.int64)}
