"""The input polynomial of a macro step (cosim.participant: ``coeffs[i, j]`` multiplies ``s**i``
for input component ``j``), evaluated inside a model's micro-step kernel. Pure numerics, like
cosim.jit and cosim.newmark: the framework modules a model kernel may import."""

from __future__ import annotations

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


__all__ = ["eval_poly"]
