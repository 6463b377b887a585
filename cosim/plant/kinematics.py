"""2-D point-mass kinematics and wind models (pure functions, batched torch tensors).

Conventions
-----------
Tensors have shape ``(..., 2)`` (typically ``(E, N, 2)``: environments x UAVs x axes).
Every function is pure: state in, state out; randomness only through the ``generator``
argument (a ``torch.Generator`` or, for per-environment streams, a sequence of generators,
one per leading index).

Kinematics (one sub-step of length ``h``, acceleration ``a`` held):

* unconstrained exact integration: ``v1 = v0 + a h``, ``p1 = p0 + v0 h + a h^2 / 2``;
* the speed limit is applied to the end velocity, ``v1 <- v1 * min(1, v_max / |v1|)``, and the
  position is advanced with the trapezoid of the start and the (clipped) end velocity,
  ``p1 = p0 + (v0 + v1) h / 2``. When no clipping happens this *is* the exact formula above
  (``(v0 + v0 + a h) h / 2 = v0 h + a h^2 / 2``); when it does, the displacement stays bounded by
  ``v_max h`` (no speed-limit overshoot inside the sub-step).

Because the acceleration is held, splitting an interval into more sub-steps changes nothing in
the unconstrained case (the formula is exact); with the speed limit active the result depends
only weakly on the sub-step length. The world always integrates with sub-steps of at most
``substep_s`` (equal sub-steps, ``ceil(dt / substep_s)`` of them), so a 1.0 s control interval is
computed exactly like ten 0.1 s intervals.

Wind (``velocity`` of the air mass, added to the UAV's own velocity for the position update;
the UAV's state velocity ``v`` is its velocity relative to the air, which is what it controls and
observes):

* ``"none"``: no wind.
* ``"gaussian"``: white-noise wind. Over a window of length ``GAUSSIAN_WIND_REF_S`` (0.1 s, the
  paper's control interval) the wind velocity is i.i.d. ``N(0, std^2)`` per axis, so the position
  displacement over such a window has std ``std * 0.1 s``. For an arbitrary sub-step ``h`` the
  displacement is ``std * sqrt(h * GAUSSIAN_WIND_REF_S) * xi`` (``xi ~ N(0, 1)`` per axis): a
  Brownian position perturbation with diffusion coefficient ``D = std^2 * ref / 2`` per axis.
  Its variance over an interval ``T`` is ``std^2 * ref * T`` however ``T`` is split, so the
  statistics of the world do not depend on the control interval or on ``substep_s``.
* ``"ou"``: Ornstein-Uhlenbeck wind velocity ``dw = -w / tau dt + std sqrt(2 / tau) dW`` with
  stationary std ``std`` per axis and correlation time ``tau``. Over a sub-step ``h`` the pair
  (end wind velocity, integrated displacement ``X = int w dt``) is sampled *exactly* from its
  conditional bivariate Gaussian given the start wind velocity, so any sub-step length gives the
  same process.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch

GAUSSIAN_WIND_REF_S = 0.1
"""Window (s) over which the ``"gaussian"`` wind velocity is i.i.d. ``N(0, std^2)``."""

WIND_MODELS = ("none", "gaussian", "ou")

GeneratorLike = torch.Generator | Sequence[torch.Generator]


# ----------------------------------------------------------------------------- randomness
def standard_normal(
    shape: Sequence[int],
    generator: GeneratorLike,
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """``N(0, 1)`` samples of ``shape`` drawn from ``generator``.

    With a sequence of generators, slice ``i`` along the first axis is drawn from
    ``generator[i]`` (one independent stream per environment); ``len(generator)`` must equal
    ``shape[0]``. A single generator draws the whole tensor at once (fast path).
    """
    shape = tuple(int(s) for s in shape)
    if isinstance(generator, torch.Generator):
        return torch.randn(shape, generator=generator, dtype=dtype, device=device)
    gens = list(generator)
    if len(gens) != shape[0]:
        raise ValueError(f"{len(gens)} generators for a leading dimension of {shape[0]}")
    return torch.stack(
        [torch.randn(shape[1:], generator=g, dtype=dtype, device=device) for g in gens]
    )


def standard_uniform(
    shape: Sequence[int],
    generator: GeneratorLike,
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """``U[0, 1)`` samples; same generator conventions as :func:`standard_normal`."""
    shape = tuple(int(s) for s in shape)
    if isinstance(generator, torch.Generator):
        return torch.rand(shape, generator=generator, dtype=dtype, device=device)
    gens = list(generator)
    if len(gens) != shape[0]:
        raise ValueError(f"{len(gens)} generators for a leading dimension of {shape[0]}")
    return torch.stack(
        [torch.rand(shape[1:], generator=g, dtype=dtype, device=device) for g in gens]
    )


# ----------------------------------------------------------------------------- kinematics
def clip_norm(x: torch.Tensor, max_norm: float) -> torch.Tensor:
    """Scale each vector (last axis) so that its Euclidean norm is at most ``max_norm``."""
    norm = torch.linalg.vector_norm(x, dim=-1, keepdim=True)
    scale = torch.clamp(max_norm / torch.clamp(norm, min=torch.finfo(x.dtype).tiny), max=1.0)
    return x * scale


def action_to_accel(action: torch.Tensor, max_accel_mps2: float) -> torch.Tensor:
    """Map a normalised action (``|a| <= 1`` after clipping) to an acceleration in m/s^2.

    The action's norm is clipped to 1 (so both the magnitude and the direction are bounded),
    then scaled by ``max_accel_mps2``. Non-finite actions are rejected.
    """
    if not bool(torch.isfinite(action).all()):
        raise ValueError("action contains NaN or inf")
    return clip_norm(action, 1.0) * max_accel_mps2


def integrate_substep(
    p: torch.Tensor, v: torch.Tensor, a: torch.Tensor, h: float, max_speed: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advance position ``p`` and (air-relative) velocity ``v`` by ``h`` seconds with ``a`` held.

    Exact constant-acceleration integration; the end speed is clipped to ``max_speed`` and the
    position uses the trapezoid of start and clipped end velocity (identical to
    ``p + v h + a h^2 / 2`` whenever no clipping occurs). Returns ``(p1, v1)``.
    """
    v1 = clip_norm(v + a * h, max_speed)
    p1 = p + (v + v1) * (0.5 * h)
    return p1, v1


# ----------------------------------------------------------------------------- wind
def gaussian_wind_displacement(
    shape: Sequence[int],
    h: float,
    std_mps: float,
    generator: GeneratorLike,
    *,
    ref_s: float = GAUSSIAN_WIND_REF_S,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """Wind displacement (m) over a sub-step ``h`` under the white-noise ``"gaussian"`` model.

    ``std_mps * sqrt(h * ref_s) * xi``; at ``h == ref_s`` this is a wind velocity
    ``N(0, std^2)`` held for the sub-step. Variance over any interval ``T``: ``std^2 ref_s T``.
    """
    xi = standard_normal(shape, generator, dtype=dtype, device=device)
    return xi * (std_mps * math.sqrt(h * ref_s))


class OUCoefficients(NamedTuple):
    """Exact one-step transition of the OU wind over ``h`` (per axis, Python floats).

    Given ``w0``: ``w1 = decay * w0 + s_w * xi1`` and
    ``X = gain * w0 + (cov / var_w) * (s_w * xi1) + s_x * xi2`` (``X`` = displacement).
    """

    decay: float  # exp(-h / tau)
    gain: float  # tau * (1 - exp(-h / tau)): mean displacement per unit start wind
    s_w: float  # sqrt(Var(w1 | w0))
    x_on_w: float  # Cov(w1, X | w0) / Var(w1 | w0) (regression of X on the w1 noise)
    s_x: float  # sqrt(Var(X | w0, w1))


def ou_coefficients(h: float, tau_s: float, std_mps: float) -> OUCoefficients:
    """Transition coefficients of the OU wind over a step ``h`` (computed in float64).

    With ``a = exp(-h / tau)`` and ``sigma = std_mps``:
    ``Var(w1) = sigma^2 (1 - a^2)``, ``Cov(w1, X) = sigma^2 tau (1 - a)^2``,
    ``Var(X) = 2 sigma^2 tau (h - 2 tau (1 - a) + tau (1 - a^2) / 2)``.
    """
    if h <= 0 or tau_s <= 0:
        raise ValueError("h and tau_s must be > 0")
    x = h / tau_s
    one_m_a = -math.expm1(-x)  # 1 - a
    a = 1.0 - one_m_a
    one_m_a2 = -math.expm1(-2.0 * x)  # 1 - a^2
    var_w = std_mps**2 * one_m_a2
    cov = std_mps**2 * tau_s * one_m_a**2
    if x < 1e-3:  # series of h - 2 tau (1 - a) + tau (1 - a^2) / 2 = tau (x^3/3 - x^4/4 + ...)
        bracket = tau_s * (x**3 / 3.0 - x**4 / 4.0 + 7.0 * x**5 / 60.0)
    else:
        bracket = h - 2.0 * tau_s * one_m_a + 0.5 * tau_s * one_m_a2
    var_x = 2.0 * std_mps**2 * tau_s * bracket
    if var_w > 0:
        x_on_w = cov / var_w
        var_x_cond = max(var_x - cov * cov / var_w, 0.0)
    else:
        x_on_w = 0.0
        var_x_cond = 0.0
    return OUCoefficients(
        decay=a,
        gain=tau_s * one_m_a,
        s_w=math.sqrt(var_w),
        x_on_w=x_on_w,
        s_x=math.sqrt(var_x_cond),
    )


def ou_stationary_sample(
    shape: Sequence[int],
    std_mps: float,
    generator: GeneratorLike,
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """A draw from the OU wind's stationary law ``N(0, std^2)`` per axis."""
    return standard_normal(shape, generator, dtype=dtype, device=device) * std_mps


def ou_step(
    w: torch.Tensor,
    h: float,
    tau_s: float,
    std_mps: float,
    generator: GeneratorLike,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact OU transition over ``h``: returns ``(w1, displacement)`` (m/s, m).

    Draws two standard normal tensors shaped like ``w`` (end wind, then displacement noise).
    """
    c = ou_coefficients(h, tau_s, std_mps)
    xi1 = standard_normal(w.shape, generator, dtype=w.dtype, device=w.device)
    xi2 = standard_normal(w.shape, generator, dtype=w.dtype, device=w.device)
    noise_w = xi1 * c.s_w
    w1 = w * c.decay + noise_w
    disp = w * c.gain + noise_w * c.x_on_w + xi2 * c.s_x
    return w1, disp


def ou_displacement_variance(t: float, tau_s: float, std_mps: float) -> float:
    """Variance (per axis) of ``int_0^t w`` for a *stationary* OU wind: for tests and docs.

    ``2 sigma^2 tau (t - tau (1 - exp(-t / tau)))``.
    """
    return 2.0 * std_mps**2 * tau_s * (t + tau_s * math.expm1(-t / tau_s))


def gaussian_displacement_variance(
    t: float, std_mps: float, ref_s: float = GAUSSIAN_WIND_REF_S
) -> float:
    """Variance (per axis) of the ``"gaussian"`` wind displacement over ``t`` seconds."""
    return std_mps**2 * ref_s * t


# ----------------------------------------------------------------------------- geometry
def first_disc_entry(
    p0: torch.Tensor, p1: torch.Tensor, center: torch.Tensor, radius: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """First entry of the segment ``p0 -> p1`` into the closed disc ``|p - center| <= radius``.

    Returns ``(hit, s)``: ``hit`` (bool, shape ``p0.shape[:-1]``) and the fraction
    ``s in [0, 1]`` along the segment at the first point inside the disc (0 if ``p0`` is already
    inside; meaningless where ``hit`` is False). The segment is the straight line between the
    sub-step's end points (the path inside a sub-step is approximated as linear).
    """
    d = p1 - p0
    f = p0 - center
    a = (d * d).sum(-1)
    b = 2.0 * (f * d).sum(-1)
    c = (f * f).sum(-1) - radius * radius
    inside0 = c <= 0
    disc = b * b - 4.0 * a * c
    safe_a = torch.where(a > 0, a, torch.ones_like(a))
    root = (-b - torch.sqrt(torch.clamp(disc, min=0.0))) / (2.0 * safe_a)
    crosses = (a > 0) & (disc >= 0) & (root >= 0) & (root <= 1)
    hit = inside0 | crosses
    s = torch.where(inside0, torch.zeros_like(root), torch.clamp(root, 0.0, 1.0))
    return hit, s
