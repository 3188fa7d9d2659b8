"""TorchRL transforms that put a filter between an env's noisy sensor and the agent.

``TransformedEnv(env, ParticleFilterTransform())`` keeps one particle cloud per env (per row of any
batch shape, ``[]`` and ``SerialEnv``/``ParallelEnv`` included), reads the action taken at each step,
updates the cloud with the new reading, and writes the estimate under ``observation`` (the raw value
moves to ``measurement``). :class:`KalmanFilterTransform` does the same with the exact Kalman filter
(extended Kalman for the radar model, one 1-D Kalman filter per radar on the car), so every
experiment can compare none / kf / pf.

The transforms are thin adapters: the maths is in :mod:`torchpf.filter` and :mod:`torchpf.kalman`,
what is filtered in the env's :meth:`state_space_model` (found from the env the transform is
appended to when ``model=None``). The model's hooks say which key the likelihood reads
(``model.observation_key``, the transform's ``in_keys``), how an action becomes a control
(``model.control``), and what to write (``model.output``, under the transform's ``out_keys``).

What lives where:

* the filter's state lives in the tensordict, beside the env's own episode state, registered in the
  observation and the state specs: the cloud under ``("pf", "_particles")``/``("pf", "_log_weights")``
  (TorchRL collectors drop keys starting with ``_``, so clouds never reach replay buffers), the
  diagnostics ``("pf", "ess")``, ``("pf", "log_evidence")``, ``("pf", "collapses")``, shaped
  ``[*B, 1]`` like TorchRL's other per-env scalars (``[*B, 5]`` for the car's per-radar filter). An
  evaluation rollout on the same env therefore cannot disturb a collector's filters. On a partial
  reset (the ``_reset`` mask) only the reset rows get a fresh cloud (drawn for those rows alone);
  every other row's state is left unchanged;
* the module holds its settings, a model given as ``model=`` (its parameters are its
  ``state_dict``), and its random generator. A model found from the env is derived state: it is
  re-derived from the new parent after ``clone()`` or re-attachment, and is not in the ``state_dict``;
* randomness: ``transform.generator`` is ``None`` by default, and the filter draws from torch's
  global RNG (``torch.manual_seed`` reproduces it); ``seed=`` or :meth:`set_seed` gives it its own
  ``torch.Generator``, saved by ``state_dict()`` (as extra state). ``TransformedEnv.set_seed``
  seeds only the base env: :func:`seed_filters` seeds every filter inside an env or a ``Compose``.
  A :class:`torchpf.rng.BlockGenerators` as ``transform.generator`` gives each block of env rows its
  own generator (independent runs sharing one batch, each drawing what it draws alone).

A normalising transform (``ObservationNorm``, ``VecNorm``) placed *before* the filter on the key it
reads or writes triggers a warning: the filter needs raw readings; put the normaliser after it.

Example::

    >>> from torchrl.envs import TransformedEnv
    >>> from envs.grid import GridNavEnv
    >>> from torchpf import ParticleFilterTransform
    >>> env = TransformedEnv(GridNavEnv(batch_size=[8]), ParticleFilterTransform(num_particles=200, seed=0))
    >>> td = env.rollout(50, break_when_any_done=False)
    >>> td["next", "observation"].shape, td["next", "pf", "ess"].shape
    (torch.Size([8, 50, 2]), torch.Size([8, 50, 1]))
"""

from __future__ import annotations

import operator
import sys
import warnings
from pathlib import Path
from typing import NamedTuple

import tensordict
import torch
import torchrl
from tensordict import TensorDictBase
from tensordict.utils import unravel_key
from torch import Tensor, nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import Compose, EnvBase, ObservationNorm, Transform, TransformedEnv, VecNorm, VecNormV2
from torchrl.envs.batched_envs import BatchedEnvBase

from torchpf import rng
from torchpf.filter import FilterState, ParticleFilter
from torchpf.fit import OnlineNoiseFit
from torchpf.kalman import KalmanFilter, KalmanState, check_model

DEFAULT_NUM_PARTICLES = 500  # the paper's grid filter; models may carry their own count
NORMALISERS = (ObservationNorm, VecNorm, VecNormV2)


def find_state_space_model(env: EnvBase):
    """The ``state_space_model()`` of ``env``, looking through transformed and batched envs.

    ``SerialEnv``/``ParallelEnv`` sub-envs: the model of the first worker's env is used (TorchRL keeps a
    constructor and a kwargs dict per worker). Raises ``ValueError`` when no model can be found.
    """
    seen = env
    while seen is not None:
        if isinstance(seen, TransformedEnv):
            seen = seen.base_env
        elif isinstance(seen, BatchedEnvBase):
            sub = seen.create_env_fn[0](**seen.create_env_kwargs[0])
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


def seed_filters(module: nn.Module, seed: int | None) -> None:
    """Call :meth:`set_seed` on every filter transform inside ``module`` (a ``TransformedEnv``, a
    ``Compose``, a transform). ``TransformedEnv.set_seed`` reaches only the base env."""
    for sub in module.modules():
        if isinstance(sub, _FilterTransform):
            sub.set_seed(seed)


def _flat_transforms(transform: Transform):
    if isinstance(transform, Compose):
        for t in transform.transforms:
            yield from _flat_transforms(t)
    else:
        yield transform


_LIBRARIES = tuple(str(Path(m.__file__).parent) for m in (torch, torchrl, tensordict)) + (str(Path(__file__).parent),)


def _outside_libraries(frame) -> int:
    """The ``stacklevel``, for a warning issued in ``frame`` (``sys._getframe()`` of the function that warns), of
    the first caller outside torch, TorchRL, tensordict and torchpf: the warning then points to the user's line,
    however deep in an env's reset it was found."""
    level = 1
    while frame is not None and frame.f_code.co_filename.startswith(_LIBRARIES):
        frame, level = frame.f_back, level + 1
    return level


def _shaped(t: Tensor, shape) -> Tensor:
    """``t.reshape(shape)``, or ``t`` itself when it has that shape already (no op at all)."""
    return t if t.shape == shape else t.reshape(shape)


def _zeros_like_layout(like: Tensor, shape: tuple) -> Tensor:
    """Zeros of ``shape`` (the leading dim may differ from ``like``'s), particle-last in memory (``[..., D, N]``
    behind a ``[..., N, D]`` view) when ``like`` is."""
    if like.dim() >= 2 and not like.is_contiguous() and like.transpose(-1, -2).is_contiguous():
        return like.new_zeros((*shape[:-2], shape[-1], shape[-2])).transpose(-1, -2)
    return like.new_zeros(shape)


def _same_device(generator: torch.Generator, device: torch.device) -> bool:
    return generator.device.type == device.type and (device.index is None or generator.device.index == device.index)


class _FilterTransform(Transform):
    """Shared machinery: keys, model resolution, seeding, spec registration, state (un)packing, reset
    and step. Subclasses say which filter to build and how its state tuple is laid out."""

    invertible = False
    state_class: type[NamedTuple]
    # state fields kept private (dropped by collectors) vs. public diagnostics
    private_fields: tuple[str, ...]
    diagnostic_fields: tuple[str, ...] = ("log_evidence", "collapses")  # per-row scalars: [*B, 1]

    def __init__(self, model, *, out_key, measurement_key, prefix: str, seed: int | None):  # the subclasses' defaults
        for name, key in (("out_key", out_key), ("measurement_key", measurement_key)):
            if not isinstance(key, (str, tuple)) or not key or (
                    isinstance(key, tuple) and not all(isinstance(k, str) and k for k in key)):
                raise ValueError(f"{name} must be a tensordict key (a str or a tuple of str), got {key!r}")
        if unravel_key(out_key) == unravel_key(measurement_key):
            raise ValueError(f"out_key and measurement_key must differ, both are {out_key!r}")
        if not isinstance(prefix, str) or not prefix or prefix.startswith("_"):
            raise ValueError(f"prefix must be a non-empty str not starting with '_', got {prefix!r}")
        if model is not None and not isinstance(model, nn.Module):
            raise ValueError(f"model must be a torchpf.models.StateSpaceModel (an nn.Module), got "
                             f"{type(model).__name__}")
        super().__init__(out_keys=[out_key])
        self.__dict__["_derived"] = None  # (model, filter) for the current parent: see _resolve
        if model is not None:
            self._modules["model"] = model  # a registered submodule, read through the ``model`` property
        self.out_key = unravel_key(out_key)
        self.measurement_key = unravel_key(measurement_key)
        self.prefix = prefix
        self.set_seed(seed)

    # -- model and filter ------------------------------------------------------------------------
    def _build_filter(self, model):
        raise NotImplementedError

    def _resolve(self) -> tuple[nn.Module, nn.Module]:
        """``(model, filter)``: the ``model=`` given, or the parent env's model moved to its device."""
        derived = self.__dict__["_derived"]
        if derived is not None:
            return derived
        model = self._modules.get("model")
        parent = self.parent
        if model is None:
            if parent is None:
                raise ValueError(f"{type(self).__name__} has no model: append it to an env with "
                                 "state_space_model(), or pass model=")
            model = find_state_space_model(parent)
        if parent is not None:
            if parent.device is not None:
                model = model.to(parent.device)
            self._warn_if_normalised(parent, model)
        derived = (model, self._build_filter(model))
        self.__dict__["_derived"] = derived
        return derived

    def _forget(self) -> None:
        self.__dict__["_derived"] = None

    @property
    def model(self) -> nn.Module:
        """The state-space model filtered: the ``model=`` given, else the parent env's."""
        return self._resolve()[0]

    @property
    def filter(self):
        """The underlying :class:`ParticleFilter` or :class:`KalmanFilter`."""
        return self._resolve()[1]

    def _known_model(self):
        """The model if it is given or can be found now (``None`` before the transform is attached)."""
        if "model" in self._modules or self.__dict__["_derived"] is not None:
            return self.model
        try:  # from the parent env: no parent, or none with a model, raises
            return self.model
        except ValueError:
            return None

    @property
    def in_keys(self) -> list:
        """``[the key the likelihood reads]`` (``[]`` while no model is known)."""
        model = self._known_model()
        return [] if model is None else [unravel_key(model.observation_key)]

    def _warn_if_normalised(self, parent: EnvBase, model) -> None:
        keys = {unravel_key(model.observation_key), self.out_key}
        env = parent
        while isinstance(env, TransformedEnv):
            for t in _flat_transforms(env.transform):
                hit = keys & set(t.out_keys or t.in_keys) if isinstance(t, NORMALISERS) else set()
                if hit:
                    warnings.warn(f"{type(t).__name__} precedes {type(self).__name__} on {sorted(hit, key=str)}: "
                                  "the filter takes normalised values for raw readings (its likelihood and "
                                  "estimate are then wrong); place the normalising transform after the filter",
                                  UserWarning, stacklevel=_outside_libraries(sys._getframe()))
            env = env.base_env

    # -- TorchRL's parent bookkeeping: a model found from the env belongs to that env ----------------
    def set_container(self, container) -> None:
        super().set_container(container)
        self._forget()

    def reset_parent(self) -> None:
        super().reset_parent()
        self._forget()

    def empty_cache(self) -> None:
        super().empty_cache()
        self._forget()

    def clone(self):
        copy = super().clone()
        copy._forget()
        copy.generator = rng.copy_generator(self.generator)  # its own generator, in the same state
        return copy

    # -- seeding ---------------------------------------------------------------------------------
    def set_seed(self, seed: int | None) -> None:
        """Give the filter its own ``torch.Generator`` seeded with ``seed`` (``None``: draw from torch's
        global RNG). ``TransformedEnv.set_seed`` does not reach it: see :func:`seed_filters`."""
        if seed is not None:
            try:
                seed = operator.index(seed)
            except TypeError:
                raise ValueError(f"seed must be an int or None, got {seed!r}") from None
        self._seed = seed
        self.generator = None if seed is None else torch.Generator().manual_seed(seed)

    def _generator(self, device: torch.device) -> torch.Generator | None:
        gen = self.generator
        if gen is not None and not _same_device(gen, device):  # first use on another device: same seed there
            if isinstance(gen, rng.BlockGenerators):
                raise ValueError(f"the filter's BlockGenerators are on {gen.device}, its readings on {device}: "
                                 "give it generators on the readings' device")
            gen = self.generator = torch.Generator(device=device).manual_seed(self._seed)
        return gen

    def get_extra_state(self) -> dict:
        gen = self.generator
        state = {"seed": self._seed, "generator": None if gen is None else gen.get_state(),
                 "device": None if gen is None else str(gen.device)}
        if isinstance(gen, rng.BlockGenerators):  # a state per block, and the blocks' sizes
            state["block_sizes"] = list(gen.sizes)
        return state

    def set_extra_state(self, state: dict) -> None:
        self._seed = state["seed"]
        if state["generator"] is None:
            self.generator = None
        elif "block_sizes" in state:
            gens = [torch.Generator(device=state["device"]) for _ in state["block_sizes"]]
            self.generator = rng.BlockGenerators(gens, state["block_sizes"])
            self.generator.set_state(state["generator"])
        else:
            self.generator = torch.Generator(device=state["device"])
            self.generator.set_state(state["generator"])

    # -- state fields and their tensordict layout --------------------------------------------------
    def _state_fields(self, model) -> dict[str, tuple[tuple, torch.dtype]]:
        """Each state field's trailing shape (after the filter batch ``[*B, *model.batch_shape]``) and dtype."""
        raise NotImplementedError

    def _diagnostics(self, state) -> dict[str, Tensor]:
        return {}

    def _key(self, field: str):
        return (self.prefix, f"_{field}" if field in self.private_fields else field)

    def _diag_shape(self, batch: torch.Size, model) -> torch.Size:
        """A per-filter scalar's shape in the tensordict: ``[*B, 1]``, or ``[*B, *model.batch_shape]``."""
        return batch + (model.batch_shape if len(model.batch_shape) else torch.Size([1]))

    def _td_shapes(self, batch: torch.Size, model) -> dict[str, tuple[torch.Size, torch.dtype]]:
        fb = batch + model.batch_shape
        out = {}
        for field, (trailing, dtype) in self._state_fields(model).items():
            shape = self._diag_shape(batch, model) if field in self.diagnostic_fields else fb + trailing
            out[field] = (shape, dtype)
        return out

    # -- specs -----------------------------------------------------------------------------------
    def _add_specs(self, spec: Composite, with_outputs: bool) -> Composite:
        model = self.model
        batch, device = torch.Size(spec.shape), spec.device
        for field, (shape, dtype) in self._td_shapes(batch, model).items():
            spec[self._key(field)] = Unbounded(shape=shape, dtype=dtype, device=device)
        if with_outputs:
            for name in self._diagnostics_names():
                spec[(self.prefix, name)] = Unbounded(shape=self._diag_shape(batch, model),
                                                      dtype=torch.get_default_dtype(), device=device)
        return spec

    def _diagnostics_names(self) -> tuple[str, ...]:
        return ()

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        keys = list(observation_spec.keys(True, True))
        for role, key in (("out_key", self.out_key), ("the model's observation_key",
                                                      unravel_key(self.model.observation_key))):
            if key not in keys:
                raise ValueError(f"{type(self).__name__}: {role} {key!r} is not in the env's observation spec "
                                 f"(keys: {keys})")
        observation_spec[self.measurement_key] = observation_spec[self.out_key].clone()
        return self._add_specs(observation_spec, with_outputs=True)

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        if input_spec["full_state_spec"] is None:
            input_spec["full_state_spec"] = Composite(shape=input_spec.shape, device=input_spec.device)
        input_spec["full_state_spec"] = self._add_specs(input_spec["full_state_spec"], with_outputs=False)
        return input_spec

    # -- state in and out of tensordicts -----------------------------------------------------------
    def _read_state(self, tensordict: TensorDictBase, model):
        values = [tensordict.get(self._key(f), None) for f in self.state_class._fields]
        if any(v is None for v in values):
            return None
        fb = tensordict.batch_size + model.batch_shape
        return self.state_class(*(_shaped(v, fb) if f in self.diagnostic_fields else v
                                  for f, v in zip(self.state_class._fields, values)))

    def _write(self, td: TensorDictBase, state, model, flt) -> TensorDictBase:
        diag = self._diag_shape(td.batch_size, model)
        for field, value in zip(self.state_class._fields, state):
            td.set(self._key(field), _shaped(value, diag) if field in self.diagnostic_fields else value)
        for name, value in self._diagnostics(state).items():
            td.set((self.prefix, name), _shaped(value, diag))
        raw = self._raw(td)
        td.set(self.measurement_key, raw)
        td.set(self.out_key, _shaped(self._output(model, flt.estimate(state), raw.dtype), raw.shape))
        return td

    def _raw(self, td: TensorDictBase) -> Tensor:
        raw = td.get(self.out_key, None)
        if raw is None:
            self._missing(td, "out_key", self.out_key)
        return raw

    @staticmethod
    def _output(model, estimate: Tensor, dtype: torch.dtype) -> Tensor:
        out = model.output(estimate)
        return out if out.dtype == dtype else out.to(dtype)

    def _missing(self, td: TensorDictBase, role: str, key) -> None:
        raise ValueError(f"{type(self).__name__}: {role} {key!r} is not in the env's output (keys: "
                         f"{list(td.keys(True, True))})")

    def _measurement(self, td: TensorDictBase, model) -> Tensor:
        observation = model.measurement(td) if model.observation_key in td.keys(True) else None
        if observation is None:
            self._missing(td, "the model's observation_key", model.observation_key)
        return observation

    # -- the hooks TorchRL calls -------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        model, flt = self._resolve()
        batch = tensordict_reset.batch_size
        observation = self._measurement(tensordict_reset, model)
        gen = self._generator(observation.device)
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        if reset is None or bool(reset.all()):
            state = flt.init(batch + model.batch_shape, observation=observation, generator=gen)
            return self._write(tensordict_reset, state, model, flt)
        # The rows not reset keep their filters bit for bit through TorchRL's merge (EnvBase.reset), whether or not
        # the tensordict given holds their state: it is not read here.
        return self._write_fresh_rows(tensordict_reset, _shaped(reset, batch), observation, model, flt, gen)

    def _write_fresh_rows(self, td: TensorDictBase, env_mask: Tensor, observation: Tensor, model, flt,
                          generator) -> TensorDictBase:
        """A partial reset (the ``_reset`` mask of some envs): fresh filters are drawn and weighted for the masked
        envs only, as :meth:`ParticleFilter.reset` draws them, and only their outputs are computed. The other
        rows are zero placeholders, which TorchRL replaces with those rows' previous values when it merges the
        reset output back (no copy of the whole state is made here)."""
        batch, inner = td.batch_size, model.batch_shape
        n_env, per_env = batch.numel(), inner.numel()
        rows = _shaped(env_mask, (n_env,)).nonzero().squeeze(-1)  # [k] env rows
        k = rows.numel()
        flat_obs = _shaped(observation, (n_env * per_env, *observation.shape[len(batch) + len(inner):]))
        filter_rows = rows if not len(inner) else (
            rows.unsqueeze(-1) * per_env + torch.arange(per_env, device=rows.device)).reshape(-1)
        fresh = flt.init((k * per_env,), observation=flat_obs.index_select(0, filter_rows),
                         generator=rng.select(generator, filter_rows, n_env * per_env))

        def place(key, value: Tensor, shape) -> None:  # [k * per_env, ...] -> [*B, *shape], zeros elsewhere
            value = _shaped(value, (k, *shape))
            full = _zeros_like_layout(value, (n_env, *shape))
            td.set(key, _shaped(full.index_copy_(0, rows, value), (*batch, *shape)))

        diag = self._diag_shape(torch.Size(), model)
        for field, value in zip(self.state_class._fields, fresh):
            place(self._key(field), value, diag if field in self.diagnostic_fields else (*inner, *value.shape[1:]))
        for name, value in self._diagnostics(fresh).items():
            place((self.prefix, name), value, diag)
        raw = self._raw(td)
        estimate = self._fresh_estimate(flt, fresh)
        estimate = self._output(model, _shaped(estimate, (k, *inner, *estimate.shape[1:])), raw.dtype)
        td.set(self.measurement_key, raw)
        place(self.out_key, estimate, raw.shape[len(batch):])
        return td

    def _fresh_estimate(self, flt, state) -> Tensor:
        """The estimate of a state fresh from ``flt.init``."""
        return flt.estimate(state)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        model, flt = self._resolve()
        state = self._read_state(tensordict, model)
        if state is None:
            raise KeyError(f"{type(self).__name__}: no filter state in the tensordict passed to step(); "
                           "call env.reset() first and pass its output on")
        observation = self._measurement(next_tensordict, model)
        control = model.control(tensordict)
        state = flt.step(state, observation, control, generator=self._generator(observation.device))
        return self._write(next_tensordict, state, model, flt)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(f"{type(self).__name__} filters inside an env (it needs the env's "
                                  "step order); append it to a TransformedEnv")

    # -- printing --------------------------------------------------------------------------------
    def _settings(self) -> dict:
        return {}

    def __repr__(self) -> str:
        fields = {"in_keys": self.in_keys, "out_keys": self.out_keys, **self._settings(),
                  "measurement_key": self.measurement_key, "prefix": self.prefix, "seed": self._seed}
        return f"{type(self).__name__}({', '.join(f'{k}={v!r}' for k, v in fields.items())})"


class ParticleFilterTransform(_FilterTransform):
    """A :class:`torchpf.ParticleFilter` as a TorchRL transform (see the module docstring).

    Args:
        model: the state-space model; ``None`` takes ``env.state_space_model()`` from the env it is
            appended to (re-derived after ``clone()`` or re-attachment).
        num_particles: particles per filter; ``None`` takes the model's ``num_particles`` attribute if it
            has one (the car's per-radar filter: 30), else 500 (the paper's grid filter).
        resampling, ess_threshold, gradient: as :class:`torchpf.ParticleFilter`.
        out_key: where the estimate goes (default ``"observation"``); its raw value moves to
            ``measurement_key`` (default ``"measurement"``).
        prefix: the sub-tensordict holding state and diagnostics (default ``"pf"``).
        seed: seed of the filter's own ``torch.Generator`` (default ``None``: torch's global RNG).
        compile: forwarded to the filter (opt-in ``torch.compile``), if the filter supports it.
        fit_noise: a :class:`torchpf.fit.OnlineNoiseFit` to fit the model's learnable observation noise
            scales online from the readings filtered (default ``None``: the scales stay as given). It needs
            ``model=`` with learnable scales; it then also writes ``(prefix, "noise_scales")`` ``[*B, P]``
            (the scales each step used), :attr:`noise_scales` reads them, and ``state_dict()`` holds its
            optimiser state. The filter itself then runs without autograd.

    Keys: reads ``in_keys`` (the model's ``observation_key``: ``"radar"`` or ``"observation"`` on the
    grid, ``"observation"`` on the car) and the action; writes ``out_keys``, ``measurement_key``,
    ``(prefix, "ess" | "log_evidence" | "collapses")`` ``[*B, 1]`` (``[*B, 5]`` per-radar on the car)
    and the cloud ``(prefix, "_particles" | "_log_weights")``.

    Example::

        >>> import torch
        >>> from torchrl.envs import Compose, RewardSum, StepCounter, TransformedEnv
        >>> from envs.grid import GridNavEnv
        >>> from torchpf import ParticleFilterTransform
        >>> pf = ParticleFilterTransform(num_particles=100)
        >>> env = TransformedEnv(GridNavEnv(), Compose(pf, StepCounter(), RewardSum()))
        >>> pf
        ParticleFilterTransform(in_keys=['radar'], out_keys=['observation'], num_particles=100, \
resampling='systematic', ess_threshold=0.5, measurement_key='measurement', prefix='pf', seed=None)
        >>> _ = torch.manual_seed(0)  # the filter draws from torch's global RNG unless given seed=
        >>> _ = env.set_seed(0)  # the env's own generator
        >>> td = env.rollout(10, break_when_any_done=False)
        >>> td["next", "observation"].shape, td["next", "measurement"].shape, td["next", "pf", "ess"].shape
        (torch.Size([10, 2]), torch.Size([10, 2]), torch.Size([10, 1]))
    """

    state_class = FilterState
    private_fields = ("particles", "log_weights")

    def __init__(self, model=None, num_particles: int | None = None, resampling: str = "systematic",
                 ess_threshold: float = 0.5, gradient: str | None = None, *, out_key="observation",
                 measurement_key="measurement", prefix: str = "pf", seed: int | None = None,
                 fit_noise: OnlineNoiseFit | None = None, **filter_kwargs):
        # validate now: bad values fail where they enter, not at the first reset
        if fit_noise is not None and not isinstance(fit_noise, OnlineNoiseFit):
            raise ValueError(f"fit_noise must be a torchpf.fit.OnlineNoiseFit or None, got {type(fit_noise).__name__}")
        ParticleFilter(nn.Module(), num_particles=DEFAULT_NUM_PARTICLES if num_particles is None
                       else num_particles, resampling=resampling, ess_threshold=ess_threshold,
                       gradient=gradient, **filter_kwargs)
        super().__init__(model, out_key=out_key, measurement_key=measurement_key, prefix=prefix, seed=seed)
        self._num_particles = num_particles
        self.filter_kwargs = dict(resampling=resampling, ess_threshold=ess_threshold, gradient=gradient,
                                  **filter_kwargs)
        self.fit_noise = fit_noise

    # -- online noise fitting (off: none of these changes a thing) ---------------------------------
    @property
    def noise_scales(self) -> dict[str, Tensor]:
        """The model's learnable noise scales now, ``{module name: sigma}`` (``{}`` without ``fit_noise``)."""
        return {} if self.fit_noise is None else self.fit_noise.scales(self.model)

    def _reset(self, tensordict, tensordict_reset):
        if self.fit_noise is None:
            return super()._reset(tensordict, tensordict_reset)
        with torch.no_grad():
            return super()._reset(tensordict, tensordict_reset)

    def _step(self, tensordict, next_tensordict):
        if self.fit_noise is None:
            return super()._step(tensordict, next_tensordict)
        with torch.no_grad():
            out = super()._step(tensordict, next_tensordict)
        model = self.model
        self.fit_noise.update(model, self._read_state(tensordict, model), self._read_state(out, model),
                              self._measurement(out, model))
        return out

    def _write(self, td, state, model, flt):
        return self._with_scales(super()._write(td, state, model, flt), model)

    def _write_fresh_rows(self, td, env_mask, observation, model, flt, generator):
        return self._with_scales(super()._write_fresh_rows(td, env_mask, observation, model, flt, generator), model)

    def _with_scales(self, td: TensorDictBase, model) -> TensorDictBase:
        if self.fit_noise is not None:
            scales = self.fit_noise.scale_vector(model)
            td.set((self.prefix, "noise_scales"), scales.expand(*td.batch_size, scales.numel()))
        return td

    def _add_specs(self, spec: Composite, with_outputs: bool) -> Composite:
        spec = super()._add_specs(spec, with_outputs)
        if with_outputs and self.fit_noise is not None:
            self.fit_noise.check(self.model)
            size = self.fit_noise.scale_vector(self.model).numel()
            spec[(self.prefix, "noise_scales")] = Unbounded(shape=(*spec.shape, size), dtype=torch.get_default_dtype(),
                                                            device=spec.device)
        return spec

    @property
    def num_particles(self) -> int | None:
        """Particles per filter (``None`` while it depends on a model not known yet)."""
        model = self._known_model()
        return self._num_particles if model is None else self.filter.num_particles

    def _build_filter(self, model):
        n = self._num_particles
        if n is None:  # the model's own count (the car's per-radar filter: 30), else the default
            n = int(getattr(model, "num_particles", DEFAULT_NUM_PARTICLES))
        return ParticleFilter(model, num_particles=n, **self.filter_kwargs)

    def _state_fields(self, model):
        dtype = torch.get_default_dtype()
        n = self.filter.num_particles
        return {"particles": ((n, model.state_dim), dtype), "log_weights": ((n,), dtype),
                "log_evidence": ((), dtype), "collapses": ((), torch.int64)}

    def _diagnostics_names(self):
        return ("ess",)

    def _fresh_estimate(self, flt, state) -> Tensor:
        # Over a row-major copy of the fresh particles: the estimate's summation order (its round-off) is then
        # that of a row-major cloud, which the pinned fixed-seed outputs, and so the trainers' runs, rely on.
        particles = state.particles.contiguous()
        return flt.estimate(FilterState(particles, *state[1:], weights=state.weights, ess=state.ess))

    def _diagnostics(self, state):
        return {"ess": ParticleFilter.ess(state)}

    def _settings(self) -> dict:
        kw = {k: v for k, v in self.filter_kwargs.items() if k != "gradient" or v is not None}
        fit = {} if self.fit_noise is None else {"fit_noise": self.fit_noise}
        return {"num_particles": self.num_particles, **kw, **fit}


class KalmanFilterTransform(_FilterTransform):
    """A :class:`torchpf.KalmanFilter` (EKF for a nonlinear sensor) as a TorchRL transform.

    Same keys as :class:`ParticleFilterTransform` with ``prefix="kf"``: state ``("kf", "_mean")``,
    ``("kf", "_cov")``, diagnostics ``("kf", "log_evidence")``, ``("kf", "collapses")`` ``[*B, 1]``.
    On the car it runs one 1-D Kalman filter per radar under the per-radar particle filter's
    turn-aware prediction (diagnostics ``[*B, 5]``); a model it cannot filter (the car's pose model:
    no Gaussian form) is refused with a ``ValueError`` when the model is known (at construction for
    ``model=``, else when the transform first meets its env).

    Example::

        >>> from torchrl.envs import TransformedEnv
        >>> from envs.grid import GridNavEnv
        >>> from torchpf import KalmanFilterTransform
        >>> env = TransformedEnv(GridNavEnv(batch_size=[4], obs_model="cartesian"), KalmanFilterTransform())
        >>> env.transform
        KalmanFilterTransform(in_keys=['observation'], out_keys=['observation'], measurement_key='measurement', \
prefix='kf', seed=None)
        >>> td = env.rollout(5, break_when_any_done=False)
        >>> td["next", "observation"].shape, td["next", "kf", "log_evidence"].shape
        (torch.Size([4, 5, 2]), torch.Size([4, 5, 1]))
    """

    state_class = KalmanState
    private_fields = ("mean", "cov")

    def __init__(self, model=None, *, out_key="observation", measurement_key="measurement",
                 prefix: str = "kf", seed: int | None = None):
        if model is not None:
            check_model(model)
        super().__init__(model, out_key=out_key, measurement_key=measurement_key, prefix=prefix, seed=seed)

    def _build_filter(self, model):
        return KalmanFilter(model)

    def _state_fields(self, model):
        d, dtype = model.state_dim, torch.get_default_dtype()
        return {"mean": ((d,), dtype), "cov": ((d, d), dtype), "log_evidence": ((), dtype),
                "collapses": ((), torch.int64)}
