"""Resolve the math library's kernel choice for each elementwise function once, on one thread.

torch sends contiguous float ``sin``, ``cos``, ``exp``, ``sqrt``, ... to oneMKL's vector math
(VML), which picks its kernel (instruction set and accuracy) lazily on a function's first call.
When that first call runs on several intra-op threads at once, one thread's chunk can be
computed by the low-accuracy kernel (pytorch/pytorch#188792, oneMKL 2024.2): results differ by
up to ~1e-4 relative, once, so the same seed stops giving the same outputs. We saw it in CI as
crossing starts whose x coordinates (cos) moved by 2 cm in the second half of the batch.
Calling every such function once on a one-element tensor (always one thread) settles the
choice before any parallel use; it costs well under a millisecond.
"""

from __future__ import annotations

_FUNCTIONS = ("sin", "cos", "tan", "asin", "acos", "atan", "sinh", "cosh", "tanh", "exp",
              "expm1", "log", "log10", "log1p", "log2", "sqrt", "rsqrt", "erf", "erfc",
              "erfinv", "abs", "sigmoid")

_done = False


def warm_math_kernels() -> None:
    """Call each VML-backed function once per float dtype, single-threaded (idempotent)."""
    global _done
    if _done:
        return
    import torch

    for dtype in (torch.float32, torch.float64):
        x = torch.full((1,), 0.5, dtype=dtype)
        for name in _FUNCTIONS:
            getattr(torch, name)(x)
    _done = True
