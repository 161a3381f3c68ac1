"""The input polynomial of a macro step (cosim.participant: ``coeffs[i, j]`` multiplies ``s**i``
for input component ``j``): evaluated inside a model's micro-step kernel (``eval_poly``) and at the
step's end (``at_one``, for the algorithm's predictions and a model's saved input). Pure numerics,
like cosim.jit and cosim.newmark: the framework modules a model kernel may import."""

from __future__ import annotations

import numpy as np

from cosim.jit import njit


@njit(cache=True, inline="always")
def eval_poly(coef, s, col):
    """Value at s in [0, 1] of the input polynomial ``sum_i coef[i, col] s**i`` over a step."""
    val = 0.0
    sp = 1.0
    for i in range(coef.shape[0]):
        val += coef[i, col] * sp
        sp *= s
    return val


def at_one(c: np.ndarray) -> np.ndarray:
    """The input polynomial ``c`` at s = 1 (the end of the step): ``c.sum(axis=0)``, whose rows
    numpy adds in order, added the same way (0.9 us against 1.6 for two rows, on every copy of
    the algorithm's critical path)."""
    if len(c) == 2:
        return c[0] + c[1]  # type: ignore[no-any-return]
    x = c[0].copy()
    for i in range(1, len(c)):
        x += c[i]
    return x


__all__ = ["eval_poly", "at_one"]
