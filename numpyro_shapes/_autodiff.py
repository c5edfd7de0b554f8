"""Forward-mode derivatives of every order up to ``order`` from one nested trace.

``[jax.jacfwd(f)(x), jax.jacfwd(jax.jacfwd(f))(x), ...]`` traces ``f`` once per order under a
growing stack of transformations: $1 + 2 + 4 + \\dots + 2^m$ copies of ``f``'s program for
orders up to $m$ (each ``jacfwd`` level doubles it). :func:`derivatives` builds the order-$m$
derivative once, with each lower order carried out of its nest as an auxiliary output
(``jacfwd(..., has_aux=True)``: the primal of each level, computed anyway), so ``f`` is traced
under $2^m$ copies only: about half the equations to trace, lower and compile for $m = 4$ (the
second-order bias), a third fewer for $m = 2$ (the first order). The values are the same
derivatives: each order is the same ``jacfwd`` of the one below.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
from jax.extend import core as jcore

__all__ = ["derivatives", "pruned", "staged", "value_grad_hessian"]


def derivatives(f: Callable[[jax.Array], Any], x: jax.Array, order: int) -> tuple:
    r"""$(f(x), Df(x), \ldots, D^{\mathrm{order}} f(x))$ by nested ``jax.jacfwd``.

    Args:
        f: ``x -> array`` of shape ``out``.
        x: the point, shape ``(k,)`` or ``()``.
        order: highest derivative (``>= 0``).

    Returns:
        tuple of ``order + 1`` arrays, $D^m f$ of shape ``out + x.shape * m`` (``jacfwd``'s layout).
    """

    def base(z):
        y = f(z)
        return y, (y,)

    g = base
    for _ in range(order):

        def g(z, inner=g):
            d, lower = jax.jacfwd(inner, has_aux=True)(z)
            return d, lower + (d,)

    return g(x)[1]


def value_grad_hessian(f: Callable[[jax.Array], jax.Array], x: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``(f(x), ∇f(x), ∇²f(x))`` from one forward-over-reverse trace of ``f`` (the Hessian is
    ``jax.hessian``'s, the value and gradient its primal outputs, not traced again)."""

    def grad_and_aux(z):
        v, g = jax.value_and_grad(f)(z)
        return g, (v, g)

    h, (v, g) = jax.jacfwd(grad_and_aux, has_aux=True)(x)
    return v, g, h


def staged(f: Callable[[jax.Array], Any], x: jax.Array) -> Callable[[jax.Array], Any]:
    """``f`` as its program: traced once at ``x``'s shape and dtype, then evaluated from the
    jaxpr, so that each later transformation of it (``jacfwd``, ``vmap``, another trace) replays
    the recorded equations instead of running ``f``'s Python again. For a NumPyro model's mean
    or log prior (handlers, distributions, argument checks) that Python costs more to trace than
    its equations; a fit differentiates it a dozen times. ``f`` may close over arrays and tracers
    of an enclosing transformation (they become the program's constants). Same values and
    derivatives as ``f``."""
    closed, shape = jax.make_jaxpr(f, return_shape=True)(x)
    run = jcore.jaxpr_as_fun(closed)
    treedef = jax.tree_util.tree_structure(shape)

    def g(z):
        return jax.tree_util.tree_unflatten(treedef, run(z))

    return g


def pruned(f: Callable[[jax.Array], Any], x: jax.Array) -> Callable[[jax.Array], Any]:
    """``f`` as the equations of its program (traced at ``x``'s shape) that its output needs.

    A model's log prior read from a trace of the whole model also renders the image (the model
    computes the mean before its observation site); the prior does not use it, but
    differentiating ``f`` would trace the render's derivatives all the same (XLA removes them
    only after they are traced, lowered and optimised). Tracing ``f`` once and dropping the
    equations the output does not depend on leaves a function whose derivatives cost only
    those of the prior. Equations with effects are kept, with everything they read.

    Args:
        f: ``x -> pytree``; may close over arrays and tracers of an enclosing transformation.
        x: a point of the argument's shape and dtype (only its type is used).

    Returns:
        ``x -> f(x)``, the same values and derivatives as ``f``.
    """
    closed, shape = jax.make_jaxpr(f, return_shape=True)(x)
    jaxpr = closed.jaxpr
    needed = {v for v in jaxpr.outvars if isinstance(v, jcore.Var)}
    kept = []
    for eqn in reversed(jaxpr.eqns):
        if eqn.effects or any(v in needed for v in eqn.outvars):
            kept.append(eqn)
            needed.update(v for v in eqn.invars if isinstance(v, jcore.Var))
    if len(kept) == len(jaxpr.eqns):
        return f
    run = jcore.jaxpr_as_fun(jcore.ClosedJaxpr(jaxpr.replace(eqns=kept[::-1]), closed.consts))
    treedef = jax.tree_util.tree_structure(shape)

    def g(z):
        return jax.tree_util.tree_unflatten(treedef, run(z))

    return g
