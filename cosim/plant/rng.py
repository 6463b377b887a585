"""Random draws of the plant from one ``torch.Generator`` or from one generator per environment.

Every random number of the world (start positions, wind) is drawn here. A single generator
draws a whole batch at once (fast path); a sequence of generators draws slice ``i`` along the
first axis from ``generator[i]``, so that a batch of E environments equals E separate runs
with the same seeds.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

GeneratorLike = torch.Generator | Sequence[torch.Generator]


def resolve_generator(
    generator: GeneratorLike | None, kept: GeneratorLike | None, n_envs: int, needed: bool
) -> torch.Generator | list[torch.Generator] | None:
    """The generator to draw from: ``generator``, else the ``kept`` one; a sequence must hold
    one generator per environment. None when there is none and none is ``needed``."""
    if generator is None:
        generator = kept
    if generator is None:
        if needed:
            raise ValueError("a torch.Generator is required (pass it to reset() or step())")
        return None
    if not isinstance(generator, torch.Generator):
        generator = list(generator)
        if len(generator) != n_envs:
            raise ValueError(f"{len(generator)} generators for {n_envs} environments")
    return generator


def _draw(
    sample, shape: Sequence[int], generator: GeneratorLike, dtype: torch.dtype,
    device: torch.device | str,
) -> torch.Tensor:
    """``sample(shape, generator=..)`` from one generator, or stacked per leading index."""
    shape = tuple(int(s) for s in shape)
    if isinstance(generator, torch.Generator):
        return sample(shape, generator=generator, dtype=dtype, device=device)
    gens = list(generator)
    if len(gens) != shape[0]:
        raise ValueError(f"{len(gens)} generators for a leading dimension of {shape[0]}")
    return torch.stack([sample(shape[1:], generator=g, dtype=dtype, device=device) for g in gens])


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
    return _draw(torch.randn, shape, generator, dtype, device)


def standard_uniform(
    shape: Sequence[int],
    generator: GeneratorLike,
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """``U[0, 1)`` samples; same generator conventions as :func:`standard_normal`."""
    return _draw(torch.rand, shape, generator, dtype, device)
