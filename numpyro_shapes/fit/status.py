r"""Diagnosis of a candidate mode: the :class:`~numpyro_shapes.fit.FitStatus` code, the gradient
norm and the Newton decrement in the model's parameters,
$\lambda^2 = \nabla\log p^\top\,[-\nabla^2\log p]^{-1}\,\nabla\log p$ (the squared distance to
the mode in units of the posterior width)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from .results import ELLIPTICITY_SITES, FitStatus


class Diagnosis(NamedTuple):
    """:func:`_status`'s verdict at one candidate mode."""

    status: jax.Array  # FitStatus code (int32)
    grad_norm: jax.Array  # |∇_θ log p|
    decrement: jax.Array  # λ² = g^T H^{-1} g


def _status(theta, names, lp, g, h, tol, boundary) -> Diagnosis:
    """FitStatus code, gradient norm and Newton decrement at a candidate mode.

    ``theta``: the candidate in the model's parameters (``{site: value}``), ``names`` its sites,
    ``lp``, ``g``: the log density and its gradient there, ``h``: ``-∇²_θ log p``. The code is
    the first that applies of ``NON_FINITE`` (anything non-finite), ``ON_BOUNDARY``
    (``|e| > 1 - boundary`` for an ellipticity site), ``NOT_A_MAXIMUM`` (``h`` not positive
    definite), ``CONVERGED`` (``λ² < tol``) and ``MAX_ITERATIONS``."""
    theta_flat, _ = ravel_pytree(theta)
    pd = jnp.min(jnp.linalg.eigvalsh(h)) > 0
    dec = g @ jnp.linalg.solve(h, g)
    finite = jnp.isfinite(lp) & jnp.all(jnp.isfinite(theta_flat)) & jnp.all(jnp.isfinite(g)) & jnp.all(jnp.isfinite(h))
    on_edge = jnp.array(False)
    for k in names:
        if k in ELLIPTICITY_SITES:
            on_edge = on_edge | (jnp.linalg.norm(jnp.atleast_1d(theta[k])) > 1.0 - boundary)
    status = jnp.where(
        ~finite,
        FitStatus.NON_FINITE,
        jnp.where(
            on_edge,
            FitStatus.ON_BOUNDARY,
            jnp.where(~pd, FitStatus.NOT_A_MAXIMUM, jnp.where(dec < tol, FitStatus.CONVERGED, FitStatus.MAX_ITERATIONS)),
        ),
    ).astype(jnp.int32)
    return Diagnosis(status, jnp.linalg.norm(g), dec)
