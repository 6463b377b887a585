"""Wind models of the plant (pure functions, batched; independent per UAV and axis).

Randomness comes only through the ``generator`` argument (one ``torch.Generator``, or one per
environment: :mod:`cosim.plant.rng`).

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

import functools
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import torch

from cosim.plant.kernels import sqrt
from cosim.plant.rng import GeneratorLike, standard_normal

if TYPE_CHECKING:
    from cosim.scenario import WindConfig

GAUSSIAN_WIND_REF_S = 0.1
"""Window (s) over which the ``"gaussian"`` wind velocity is i.i.d. ``N(0, std^2)``."""

WIND_MODELS = ("none", "gaussian", "ou")
"""The models, as ``world.wind.model`` names them."""


# ----------------------------------------------------------------------------- the models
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
    return ou_transition(w, c, xi1, xi2)


def ou_transition(w, c: OUCoefficients, xi1, xi2):
    """``(w1, displacement)`` from the start wind ``w`` and the standard normals ``xi1``
    (end wind) and ``xi2`` (displacement noise), tensors or arrays alike; ``c``'s fields are
    numbers, or arrays that broadcast against ``w`` (one sub-step length per environment)."""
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


# ----------------------------------------------------------------------------- in the world
def wind_draws(cfg: WindConfig) -> bool:
    """Whether the wind moves the UAVs, i.e. draws random numbers (a model, and ``std > 0``)."""
    return cfg.model != "none" and cfg.std_mps > 0


def initial_wind(
    cfg: WindConfig,
    shape: Sequence[int],
    generator: GeneratorLike | None,
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """Wind state at a reset: a stationary draw for ``ou``, zeros otherwise (the ``gaussian``
    wind has no memory)."""
    if cfg.model == "ou" and cfg.std_mps > 0:
        return ou_stationary_sample(shape, cfg.std_mps, generator, dtype=dtype, device=device)
    return torch.zeros(shape, dtype=dtype, device=device)


@functools.lru_cache(maxsize=256)
def _ou_coefficients_cached(h: float, tau_s: float, std_mps: float) -> OUCoefficients:
    return ou_coefficients(h, tau_s, std_mps)


def wind_substep(
    cfg: WindConfig, w: np.ndarray, h: float | np.ndarray, generator: GeneratorLike,
    draw_on: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``(wind state, displacement)`` after a sub-step ``h`` from the state ``w`` (shape of the
    positions; numpy arrays, the draws from ``generator`` as :func:`gaussian_wind_displacement`
    and :func:`ou_step` draw them), for a wind that :func:`wind_draws`. The ``gaussian`` state
    is the sub-step's mean wind velocity.

    ``h`` may be one sub-step length per environment (``(E,)`` float64): the coefficients are
    then computed per environment with the same float64 operations as for a number. With one
    generator per environment, ``draw_on`` ``(E,)`` says which environments draw (those that
    have this sub-step: an environment alone would not draw past its last one); the others
    get zero noise."""

    def normal() -> np.ndarray:
        return _normal_on(w, generator, draw_on)

    if not isinstance(h, np.ndarray):
        if cfg.model == "gaussian":
            disp = normal() * (cfg.std_mps * math.sqrt(h * GAUSSIAN_WIND_REF_S))
            return disp / h, disp
        c = _ou_coefficients_cached(h, cfg.tau_s, cfg.std_mps)
        return ou_transition(w, c, normal(), normal())  # xi1, then xi2
    col = h[:, None, None]
    if cfg.model == "gaussian":
        scale = (cfg.std_mps * sqrt(h * GAUSSIAN_WIND_REF_S)).astype(w.dtype)
        disp = normal() * scale[:, None, None]
        return disp / col.astype(w.dtype), disp
    c = _ou_coefficients_per_env(h, cfg.tau_s, cfg.std_mps, w.dtype)
    return ou_transition(w, c, normal(), normal())


def _normal_on(w: np.ndarray, generator: GeneratorLike,
               draw_on: np.ndarray | None) -> np.ndarray:
    """Standard normals shaped like ``w``; with one generator per environment, drawn only by
    the environments ``draw_on`` (zeros for the others)."""
    dtype = torch.from_numpy(w).dtype
    if isinstance(generator, torch.Generator) or draw_on is None:
        return standard_normal(w.shape, generator, dtype=dtype).numpy()
    out = np.zeros_like(w)
    idx = draw_on.nonzero()[0].tolist()
    if idx:
        out[idx] = standard_normal((len(idx), *w.shape[1:]), [generator[i] for i in idx],
                                   dtype=dtype).numpy()
    return out


def _ou_coefficients_per_env(h: np.ndarray, tau_s: float, std_mps: float,
                             dtype: type) -> OUCoefficients:
    """:func:`ou_coefficients` for ``(E,)`` sub-step lengths, each field an ``(E, 1, 1)``
    array of ``dtype`` (the float64 arithmetic of the scalar version, element by element)."""
    hh = h.astype(float)
    table = {float(x): _ou_coefficients_cached(float(x), tau_s, std_mps) for x in np.unique(hh)}
    return OUCoefficients(*(
        np.array([getattr(table[float(x)], name) for x in hh],
                 dtype=np.float64).astype(dtype)[:, None, None]
        for name in OUCoefficients._fields))
