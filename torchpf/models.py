"""State-space models: *what* is filtered, kept apart from *how* (``torchpf.filter``).

A :class:`StateSpaceModel` bundles three small pieces, each an ``nn.Module`` so that its noise
scales can be learnable ``nn.Parameter`` s (see ``torchpf.fit``):

* a prior ``p(s_0)``                 -> :class:`GaussianPrior`
* dynamics ``s' = f(s, u) + w``      -> :class:`AdditiveGaussianDynamics`, :class:`LinearGaussianDynamics`
* an observation ``log p(z | s)``    -> :class:`GaussianObservation`, :class:`LinearGaussianObservation`,
  :class:`RangeBearingObservation`

Shapes: particles ``[*B, N, D]``, log-likelihoods ``[*B, N]``, observations ``[*B, Z]``,
controls ``[*B, C]``. ``*B`` is any batch shape (the env's batch shape, plus the model's own
``batch_shape`` for models that run several independent filters per env, e.g. one per radar).

Noise is reparameterised (``mean + sigma * eps``) so gradients reach the noise scales through
the particles. Scales are stored as logs so that gradient steps keep them positive.

The hooks :meth:`StateSpaceModel.measurement`, :meth:`StateSpaceModel.control` and
:meth:`StateSpaceModel.output` tell the TorchRL transform which keys to read and what to write; a
model for a new env subclasses :class:`StateSpaceModel` and overrides only those it needs.

Example::

    >>> import torch
    >>> from torchpf.models import StateSpaceModel, GaussianPrior, LinearGaussianDynamics
    >>> from torchpf.models import LinearGaussianObservation
    >>> model = StateSpaceModel(
    ...     prior=GaussianPrior(mean=torch.zeros(2), sigma=1.0),
    ...     dynamics=LinearGaussianDynamics(state_dim=2, sigma=0.1),
    ...     observation=LinearGaussianObservation(state_dim=2, sigma=0.5),
    ... )
    >>> model.sample_prior((4,), 100).shape
    torch.Size([4, 100, 2])
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn

from torchpf import rng

LOG_2PI = math.log(2.0 * math.pi)


def _positive(name: str, value) -> Tensor:
    t = torch.as_tensor(value, dtype=torch.get_default_dtype())
    if t.numel() == 0 or not torch.isfinite(t).all() or (t <= 0).any():
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return t


class _LogScale(nn.Module):
    """A positive scale (scalar or per-dimension) stored as its log; learnable or fixed."""

    def __init__(self, name: str, value, learnable: bool):
        super().__init__()
        log = _positive(name, value).log()
        if learnable:
            self.log = nn.Parameter(log)
        else:
            self.register_buffer("log", log)

    def forward(self) -> Tensor:
        return self.log.exp()


def wrap_angle(a: Tensor) -> Tensor:
    """Wrap angles to ``[-pi, pi)``."""
    return torch.remainder(a + math.pi, 2.0 * math.pi) - math.pi


def _randn(shape, like: Tensor, generator: torch.Generator | None) -> Tensor:
    return rng.randn(shape, generator, device=like.device, dtype=like.dtype)


def particle_layout(shape: Sequence[int], like: Tensor, generator: torch.Generator | None = None,
                    noise: bool = True) -> Tensor:
    """A ``[*B, N, D]`` tensor stored particle-last (``[*B, D, N]`` in memory): standard normals, or
    uninitialised when ``noise=False``.

    The filter keeps clouds in this layout: reductions over particles and per-dimension
    likelihoods then run along contiguous memory, and the resampling gather is a row gather.
    """
    *batch, n, d = shape
    if noise:  # without a batch the N "particles" are the rows (an env's one state per row)
        t = rng.randn((*batch, d, n), generator, device=like.device, dtype=like.dtype, dim=0 if batch else -1)
    else:
        t = torch.empty((*batch, d, n), device=like.device, dtype=like.dtype)
    return t.transpose(-1, -2)


def randn_like_layout(t: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Standard normals with ``t``'s shape *and memory layout* (so ``t + noise`` is one dense pass)."""
    if t.dim() >= 2 and not t.is_contiguous() and t.transpose(-1, -2).is_contiguous():
        return particle_layout(t.shape, t, generator)
    return _randn(t.shape, t, generator)


def gaussian_log_prob(residual: Tensor, sigma: Tensor) -> Tensor:
    """Sum over the last dim of independent ``N(0, sigma^2)`` log-densities of ``residual``."""
    d = residual.shape[-1]
    sigma = sigma.expand(d) if sigma.dim() == 0 else sigma
    return -0.5 * ((residual / sigma) ** 2).sum(-1) - sigma.log().sum() - 0.5 * d * LOG_2PI


# ----------------------------------------------------------------------------------------------
# Prior
# ----------------------------------------------------------------------------------------------
class GaussianPrior(nn.Module):
    """``s_0 ~ N(mean, diag(sigma^2))``; ``mean`` is ``[D]``, ``sigma`` a scalar or ``[D]``."""

    def __init__(self, mean, sigma, learnable: bool = False):
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.get_default_dtype()).reshape(-1))
        self.scale = _LogScale("prior sigma", sigma, learnable)

    @property
    def state_dim(self) -> int:
        return self.mean.shape[0]

    def sample(self, shape: Sequence[int], generator: torch.Generator | None = None,
               observation: Tensor | None = None) -> Tensor:
        """Draw ``[*shape, D]`` prior particles (``observation`` is ignored by this prior)."""
        shape = (*shape, self.state_dim)
        eps = particle_layout(shape, self.mean, generator) if len(shape) >= 2 else _randn(shape, self.mean,
                                                                                           generator)
        return torch.addcmul(self.mean, self.scale().to(eps.dtype), eps)

    def covariance(self) -> Tensor:
        return torch.diag_embed(self.scale().expand(self.state_dim) ** 2)

    def moments(self, batch_shape: Sequence[int], observation: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Mean ``[*batch_shape, D]`` and covariance ``[*batch_shape, D, D]`` (what the Kalman filter starts
        from; ``observation`` is ignored by this prior)."""
        d = self.state_dim
        return (self.mean.expand(*batch_shape, d).clone(),
                self.covariance().to(self.mean).expand(*batch_shape, d, d).clone())


# ----------------------------------------------------------------------------------------------
# Dynamics
# ----------------------------------------------------------------------------------------------
class AdditiveGaussianDynamics(nn.Module):
    """``s' = f(s, u) + w``, ``w ~ N(0, diag(sigma^2))``; ``f(particles [*B,N,D], control [*B,C]|None)``.

    ``control`` arrives without the particle dimension: ``f`` broadcasts it (``u.unsqueeze(-2)``).
    """

    def __init__(self, f: Callable[[Tensor, Tensor | None], Tensor], state_dim: int, sigma,
                 learnable: bool = False):
        super().__init__()
        if int(state_dim) <= 0:
            raise ValueError(f"state_dim must be a positive int, got {state_dim!r}")
        self.f = f
        self.state_dim = int(state_dim)
        self.scale = _LogScale("process sigma", sigma, learnable)

    def mean(self, particles: Tensor, control: Tensor | None) -> Tensor:
        return self.f(particles, control)

    def sample(self, particles: Tensor, control: Tensor | None,
               generator: torch.Generator | None = None) -> Tensor:
        mean = self.mean(particles, control)
        # One fused pass; the noise follows the particles' memory layout (see particle_layout).
        return torch.addcmul(mean, self.scale().to(mean.dtype), randn_like_layout(mean, generator))

    def covariance(self, control: Tensor | None = None) -> Tensor:
        """The process noise covariance ``[D, D]`` (dynamics whose noise depends on the control may
        return ``[*B, D, D]``)."""
        return torch.diag_embed(self.scale().expand(self.state_dim) ** 2)

    def jacobian(self, mean: Tensor, control: Tensor | None) -> Tensor:
        raise NotImplementedError(
            f"{type(self).__name__} has no Jacobian: the Kalman filter needs LinearGaussianDynamics "
            "or a dynamics class that implements jacobian(mean, control) -> [*B, D, D]")


class LinearGaussianDynamics(AdditiveGaussianDynamics):
    """``s' = A s + B u + w``: ``A`` is ``[D, D]`` (identity by default), ``B`` ``[D, C]`` (identity)."""

    def __init__(self, state_dim: int, sigma, transition=None, control_matrix=None,
                 learnable: bool = False):
        super().__init__(self._linear, state_dim, sigma, learnable)
        d = self.state_dim
        a = torch.eye(d) if transition is None else torch.as_tensor(transition, dtype=torch.get_default_dtype())
        if a.shape != (d, d):
            raise ValueError(f"transition must be [{d}, {d}], got shape {tuple(a.shape)}")
        b = torch.eye(d) if control_matrix is None else torch.as_tensor(
            control_matrix, dtype=torch.get_default_dtype())
        if b.dim() != 2 or b.shape[0] != d:
            raise ValueError(f"control_matrix must be [{d}, C], got shape {tuple(b.shape)}")
        self.register_buffer("transition", a)
        self.register_buffer("control_matrix", b)
        self._identity_a = transition is None
        self._identity_b = control_matrix is None

    def _linear(self, s: Tensor, u: Tensor | None) -> Tensor:
        out = s if self._identity_a else s @ self.transition.mT
        if u is not None:
            bu = u if self._identity_b else u @ self.control_matrix.mT
            # u is [*B, C]; particles may carry an extra particle dim [*B, N, D] (PF) or not (KF).
            out = out + (bu.unsqueeze(-2) if out.dim() > bu.dim() else bu)
        return out

    def jacobian(self, mean: Tensor, control: Tensor | None) -> Tensor:
        return self.transition.expand(*mean.shape[:-1], self.state_dim, self.state_dim)


# ----------------------------------------------------------------------------------------------
# Observations
# ----------------------------------------------------------------------------------------------
class GaussianObservation(nn.Module):
    """``z = h(s) + v``, ``v ~ N(0, diag(sigma^2))``; ``h(particles [*B,N,D]) -> [*B,N,Z]``."""

    def __init__(self, h: Callable[[Tensor], Tensor], obs_dim: int, sigma, learnable: bool = False):
        super().__init__()
        if int(obs_dim) <= 0:
            raise ValueError(f"obs_dim must be a positive int, got {obs_dim!r}")
        self.h = h
        self.obs_dim = int(obs_dim)
        self.scale = _LogScale("observation sigma", sigma, learnable)

    def predict(self, states: Tensor) -> Tensor:
        """The noiseless observation ``h(s)``: ``[..., D] -> [..., Z]``."""
        return self.h(states)

    def residual(self, z: Tensor, z_hat: Tensor) -> Tensor:
        """``z - z_hat`` (angle components wrapped in subclasses that have them)."""
        return z - z_hat

    def log_likelihood(self, observation: Tensor, particles: Tensor) -> Tensor:
        """``log p(z | s)`` for observation ``[*B, Z]`` and particles ``[*B, N, D]`` -> ``[*B, N]``."""
        if observation.shape[-1] != self.obs_dim:
            raise ValueError(f"observation must have last dim {self.obs_dim}, got shape "
                             f"{tuple(observation.shape)}")
        r = self.residual(observation.unsqueeze(-2), self.predict(particles))
        return gaussian_log_prob(r, self.scale().to(r.dtype))

    def sample(self, states: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """A noisy observation of ``states`` ``[..., D]``."""
        z = self.predict(states)
        return z + self.scale().to(z.dtype) * _randn(z.shape, z, generator)

    def covariance(self) -> Tensor:
        return torch.diag_embed(self.scale().expand(self.obs_dim) ** 2)

    def jacobian(self, states: Tensor) -> Tensor:
        raise NotImplementedError(f"{type(self).__name__} has no Jacobian: the (extended) Kalman filter "
                                  "needs jacobian(states) -> [*B, Z, D]")


class LinearGaussianObservation(GaussianObservation):
    """``z = H s + v``; ``H`` is ``[Z, D]`` (identity by default: ``z = s + v``)."""

    def __init__(self, state_dim: int, sigma, matrix=None, learnable: bool = False):
        h = torch.eye(state_dim) if matrix is None else torch.as_tensor(matrix, dtype=torch.get_default_dtype())
        if h.dim() != 2 or h.shape[1] != state_dim:
            raise ValueError(f"observation matrix must be [Z, {state_dim}], got shape {tuple(h.shape)}")
        super().__init__(self._linear, h.shape[0], sigma, learnable)
        self.register_buffer("matrix", h)
        self._identity = matrix is None

    def _linear(self, s: Tensor) -> Tensor:
        return s if self._identity else s @ self.matrix.mT

    def log_likelihood(self, observation: Tensor, particles: Tensor) -> Tensor:
        if not self._identity:
            return super().log_likelihood(observation, particles)
        if observation.shape[-1] != self.obs_dim:
            raise ValueError(f"observation must have last dim {self.obs_dim}, got shape "
                             f"{tuple(observation.shape)}")
        # Identity H: sum the squared residual dimension by dimension (faster than a reduction
        # over a tiny inner axis; each particles[..., k] is contiguous in the filter's layout).
        sigma = self.scale().to(particles.dtype).expand(self.obs_dim)
        const = -sigma.log().sum() - 0.5 * self.obs_dim * LOG_2PI
        if torch.is_grad_enabled() and sigma.requires_grad:
            acc = None
            for k in range(self.obs_dim):
                t = ((particles[..., k] - observation[..., k, None]) / sigma[k]) ** 2
                acc = t if acc is None else acc + t
            return -0.5 * acc + const
        # No gradient to the scale: plain floats let each dimension be a subtract and one fused
        # multiply-add (2 passes per dimension instead of 4).
        coef = (-0.5 / sigma.double() ** 2).tolist()
        acc = None
        for k in range(self.obs_dim):
            r = particles[..., k] - observation[..., k, None]
            if acc is None:
                acc = torch.addcmul(const.to(r.dtype), r, r, value=coef[k])
            else:
                acc.addcmul_(r, r, value=coef[k])
        return acc

    def jacobian(self, states: Tensor) -> Tensor:
        return self.matrix.expand(*states.shape[:-1], *self.matrix.shape)


class RangeBearingObservation(GaussianObservation):
    """Radar at ``site``: ``z = (|s - site|, atan2(s_y - y0, s_x - x0)) + v``, bearing residual wrapped.

    ``sigma = (range_sigma, bearing_sigma)``. The state's first two components are the position.
    """

    def __init__(self, range_sigma: float, bearing_sigma: float, site=(0.0, 0.0), learnable: bool = False):
        super().__init__(self._range_bearing, 2, [range_sigma, bearing_sigma], learnable)
        site_t = torch.as_tensor(site, dtype=torch.get_default_dtype())
        if site_t.shape != (2,):
            raise ValueError(f"radar site must be (x, y), got {site!r}")
        self.register_buffer("site", site_t)

    def _range_bearing(self, s: Tensor) -> Tensor:
        d = s[..., :2] - self.site.to(s.dtype)
        return torch.stack([torch.hypot(d[..., 0], d[..., 1]), torch.atan2(d[..., 1], d[..., 0])], dim=-1)

    def residual(self, z: Tensor, z_hat: Tensor) -> Tensor:
        return torch.stack([z[..., 0] - z_hat[..., 0], wrap_angle(z[..., 1] - z_hat[..., 1])], dim=-1)

    def log_likelihood(self, observation: Tensor, particles: Tensor) -> Tensor:
        """As :meth:`GaussianObservation.log_likelihood`, component by component (no ``[*B, N, 2]``
        intermediates, no reduction over a tiny axis): range residual, then wrapped bearing residual."""
        if observation.shape[-1] != 2:
            raise ValueError(f"range-bearing observation must have last dim 2, got shape "
                             f"{tuple(observation.shape)}")
        sigma = self.scale().to(particles.dtype)
        site = self.site.to(particles.dtype)
        dx = particles[..., 0] - site[0]
        dy = particles[..., 1] - site[1]
        r_range = (observation[..., 0, None] - torch.hypot(dx, dy)) / sigma[0]
        r_bearing = wrap_angle(observation[..., 1, None] - torch.atan2(dy, dx)) / sigma[1]
        return -0.5 * (r_range.square() + r_bearing.square()) - sigma.log().sum() - LOG_2PI

    def invert(self, z: Tensor) -> Tensor:
        """The naive position ``site + r (cos b, sin b)`` of a reading ``[..., 2]``."""
        return self.site.to(z.dtype) + z[..., :1] * torch.stack([z[..., 1].cos(), z[..., 1].sin()], -1)

    def jacobian(self, states: Tensor) -> Tensor:
        d = states[..., :2] - self.site.to(states.dtype)
        r2 = (d**2).sum(-1).clamp_min(1e-12)
        r = r2.sqrt()
        dx, dy = d[..., 0], d[..., 1]
        row_r = torch.stack([dx / r, dy / r], -1)
        row_b = torch.stack([-dy / r2, dx / r2], -1)
        jac = torch.stack([row_r, row_b], -2)  # [*B, 2, 2]
        if states.shape[-1] > 2:
            pad = jac.new_zeros(*jac.shape[:-1], states.shape[-1] - 2)
            jac = torch.cat([jac, pad], -1)
        return jac


# ----------------------------------------------------------------------------------------------
# The bundle
# ----------------------------------------------------------------------------------------------
class StateSpaceModel(nn.Module):
    """Prior + dynamics + observation, and the hooks a TorchRL transform needs.

    Args:
        prior, dynamics, observation: the three pieces above (any objects with the same methods).
        observation_key: the tensordict key the likelihood reads (``"observation"`` for a Cartesian
            sensor, ``"radar"`` for the range-bearing reading of ``envs.grid``).
        batch_shape: extra independent filters per env (``()`` for one; ``(5,)`` for one per radar).
    """

    def __init__(self, prior: nn.Module, dynamics: nn.Module, observation: nn.Module,
                 observation_key: str | tuple = "observation", batch_shape: Sequence[int] = ()):
        super().__init__()
        self.prior = prior
        self.dynamics = dynamics
        self.observation = observation
        self.observation_key = observation_key
        self.batch_shape = torch.Size(batch_shape)

    @property
    def state_dim(self) -> int:
        return self.dynamics.state_dim

    # -- the maths the filter calls --------------------------------------------------------------
    def sample_prior(self, batch_shape: Sequence[int], num_particles: int,
                     generator: torch.Generator | None = None, observation: Tensor | None = None) -> Tensor:
        """``[*batch_shape, N, D]`` particles from the prior (a prior may use the first observation)."""
        return self.prior.sample((*batch_shape, num_particles), generator=generator, observation=observation)

    def propagate(self, particles: Tensor, control: Tensor | None = None,
                  generator: torch.Generator | None = None) -> Tensor:
        """Draw ``s' ~ p(s' | s, u)`` for every particle: ``[*B, N, D] -> [*B, N, D]``."""
        return self.dynamics.sample(particles, control, generator)

    def log_likelihood(self, observation: Tensor, particles: Tensor) -> Tensor:
        """``log p(z | s)``: observation ``[*B, Z]``, particles ``[*B, N, D]`` -> ``[*B, N]``."""
        return self.observation.log_likelihood(observation, particles)

    def estimate(self, particles: Tensor, weights: Tensor) -> Tensor:
        """Point estimate from normalised ``weights [*B, N]``: the weighted mean ``[*B, D]``.

        Override for states with angles (a circular mean).
        """
        # A batched [1, N] @ [N, D] product: one pass over the particles whatever their layout.
        return (weights.unsqueeze(-2).to(particles.dtype) @ particles).squeeze(-2)

    # -- the hooks the transform calls -----------------------------------------------------------
    def measurement(self, tensordict) -> Tensor:
        """The observation the likelihood reads, shaped ``[*env_batch, *self.batch_shape, Z]``."""
        return tensordict.get(self.observation_key)

    def control(self, tensordict) -> Tensor | None:
        """The control ``u`` the dynamics read, from the tensordict holding the action taken."""
        return None

    def output(self, estimate: Tensor) -> Tensor:
        """What the transform writes in place of the observation, from the estimate."""
        return estimate


class OptimalProposalModel(StateSpaceModel):
    """A :class:`StateSpaceModel` whose particle filter draws from the locally optimal proposal.

    For additive Gaussian dynamics ``s' = f(s, u) + w``, ``w ~ N(0, Q(u))`` with diagonal ``Q``, and an
    identity-matrix Gaussian observation ``z = s' + v``, ``v ~ N(0, R)`` with diagonal ``R``, the proposal
    ``p(s' | s, z)`` is Gaussian per dimension (Doucet, Godsill & Andrieu 2000):

    * mean ``f + k (z - f)`` with gain ``k = Q / (Q + R)``, variance ``Q R / (Q + R)``;
    * weight increment ``p(z | s) = N(z; f, Q + R)``, which depends on the particle before the move.

    So the cloud always moves toward the reading: as ``R -> 0`` the particles (and the estimate) equal
    the reading whatever the prediction missed by, and a step where the prediction is far off weighs
    particles by ``Q + R`` rather than by a narrow ``R``, where a bootstrap filter's weights would all
    underflow. A dimension whose reading is not finite is predicted only (gain 0) and its log-weight
    increment is NaN, which the filter counts as a collapse.

    The dynamics need ``mean(particles, control)`` and ``covariance(control)`` (``[..., D, D]``, read
    as its diagonal); the observation must be a :class:`LinearGaussianObservation` with the identity
    matrix.
    """

    def __init__(self, prior: nn.Module, dynamics: nn.Module, observation: nn.Module,
                 observation_key: str | tuple = "observation", batch_shape: Sequence[int] = ()):
        if not isinstance(observation, LinearGaussianObservation) or not observation._identity:
            raise ValueError(f"the optimal proposal needs a LinearGaussianObservation with the identity matrix, "
                             f"got {type(observation).__name__}")
        super().__init__(prior, dynamics, observation, observation_key, batch_shape)

    def propose(self, particles: Tensor, control: Tensor | None, observation: Tensor,
                generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """Particles ``[*B, N, D]`` moved by the proposal given ``observation [*B, D]``, and their
        log-weight increments ``log p(z | s)`` ``[*B, N]``."""
        f = self.dynamics.mean(particles, control)
        q = self.dynamics.covariance(control).diagonal(dim1=-2, dim2=-1).to(f.dtype).unsqueeze(-2)  # [*B|1, 1, D]
        r = self.observation.scale().to(f.dtype).expand(self.observation.obs_dim) ** 2
        z = observation.to(f.dtype).unsqueeze(-2)                                                  # [*B, 1, D]
        seen = torch.isfinite(z)
        total = q + r
        gain = torch.where(seen, q / total, torch.zeros_like(total))
        residual = z - f
        mean = f + gain * torch.where(seen, residual, torch.zeros_like(residual))
        sigma = torch.where(seen, q * r / total, q).sqrt()
        moved = mean + sigma * randn_like_layout(mean, generator)
        log_w = (-0.5 * residual.square() / total - 0.5 * (LOG_2PI + total.log())).sum(-1)
        return moved, log_w
