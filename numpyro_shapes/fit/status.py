r"""Diagnosis of a candidate mode: the :class:`~numpyro_shapes.fit.FitStatus` code, the gradient
norm and the Newton decrement in the model's parameters,
$\lambda^2 = \nabla\log p^\top\,[-\nabla^2\log p]^{-1}\,\nabla\log p$ (the squared distance to
the mode in units of the posterior width)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from .._linalg import eigh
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
    evals, evecs = eigh(h)  # k <= 2: no LAPACK call (numpyro_shapes._linalg)
    pd = jnp.min(evals) > 0
    dec = jnp.sum((evecs.T @ g) ** 2 / evals)  # g^T h^{-1} g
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


#: :attr:`FitStatus.LOW_INFORMATION` when the likelihood alone leaves the ellipticity at least this
#: uncertain (Cramér–Rao standard deviation along its worst direction): the data cannot place
#: it within the unit disk, whose half-width is 1, so the mode is the prior's.
LOW_INFORMATION_SIGMA = 1.0


class Information(NamedTuple):
    """What the data say at a mode (:func:`_information`)."""

    s2n: jax.Array  # (ν) S/N of the fitted model
    fisher: jax.Array  # (k, k) likelihood Fisher information J^T W J


def _information(jac: jax.Array, mean: jax.Array, weight: jax.Array) -> Information:
    r"""S/N $\nu = (\sum_p w_p\mu_p^2)^{1/2}$ and Fisher information $F = J^\top W J$ of a Gaussian
    likelihood with weights $w_p$ (0 for a pixel that does not count), mean $\mu$ ``(P,)`` and
    $J = \partial\mu/\partial\theta$ ``(P, k)`` at the mode."""
    return Information(jnp.sqrt(jnp.sum(weight * mean**2)), jac.T @ (weight[:, None] * jac))


def e_information_sigma(fisher, e_index) -> "np.ndarray":
    r"""Cramér–Rao standard deviation of the ellipticity along its worst direction, per galaxy.

    $\sigma_e = \lambda_{\max}\big[(F^{-1})_{ee}\big]^{1/2}$: the e-block of the inverse Fisher
    information (the nuisance parameters marginalised, as in the Laplace covariance). $F$ is
    inverted through its correlation matrix with a $10^{-12}$ ridge, so a direction the data do
    not constrain at all ($F$ singular: an empty stamp, every pixel masked) gives a large
    finite $\sigma_e$ instead of NaN. Host-side NumPy: no compilation.

    Args:
        fisher: ``(n, k, k)`` Fisher information (model parameters).
        e_index: positions of the ellipticity components in the parameter vector.

    Returns:
        ``(n,)`` $\sigma_e$ (``inf`` where ``fisher`` is not finite or cannot be inverted).
    """
    import numpy as np

    f = np.asarray(fisher, dtype=np.float64)
    ok = np.all(np.isfinite(f), axis=(1, 2))
    f = np.where(ok[:, None, None], f, 0.0)
    d = np.sqrt(np.maximum(np.einsum("nii->ni", f), 1e-280))  # d_i d_j stays a normal float
    corr = f / (d[:, :, None] * d[:, None, :]) + 1e-12 * np.eye(f.shape[1])
    cov = np.linalg.inv(corr) / (d[:, :, None] * d[:, None, :])
    idx = np.asarray(e_index)
    block = cov[:, idx[:, None], idx[None, :]]
    sigma = np.sqrt(np.maximum(np.linalg.eigvalsh(0.5 * (block + np.swapaxes(block, 1, 2)))[:, -1], 0.0))
    return np.where(ok & ~np.isnan(sigma), sigma, np.inf)

