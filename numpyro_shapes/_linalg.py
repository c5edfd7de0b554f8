r"""Symmetric eigenproblems and positive definite solves, in closed form for $k \le 2$.

The fast fit's Newton steps and diagnosis work on the $k \times k$ curvature of one galaxy,
vmapped over a chunk, and the paper's model has $k = 2$ free parameters ($e$) or one. There
``jnp.linalg.eigh`` and ``solve`` would lower to LAPACK custom calls, and on the jaxlib versions
in :data:`numpyro_shapes._xla.DEADLOCKING_JAXLIB` a program with LAPACK calls must run alone
(:mod:`numpyro_shapes._xla`), so the two chunk threads of a fit would take turns. For
$k \le 2$ the functions here are closed forms of a few elementwise operations: the program
has no LAPACK call, vectorises over the batch like the rest of the fit and runs beside other
programs. For $k \ge 3$ they are ``jnp.linalg``'s: an unrolled eigensolver there compiles far
longer than it saves (measured in ``docs/performance.md``).

**Eigenvalues of** $A = \begin{pmatrix} a & b \\ b & d \end{pmatrix}$ by one Jacobi rotation
(Golub & Van Loan, *Matrix Computations*, §8.5), which is exact for $k = 2$: with
$\theta = (d - a) / 2b$, $t = \operatorname{sign}\theta / (|\theta| + \sqrt{\theta^2 + 1})$
($t = 1$ for $\theta = 0$, $t = 0$ for $b = 0$), $c = 1/\sqrt{1 + t^2}$, $s = t c$:
$\lambda = (a - t b,\; d + t b)$ and $V = \begin{pmatrix} c & s \\ -s & c \end{pmatrix}$, so that
$A = V \operatorname{diag}(\lambda) V^\top$. This form keeps the small eigenvalue of an
ill-conditioned matrix to rounding relative to $\lVert A \rVert$, as LAPACK does (the root of
the characteristic polynomial would cancel).

**Solves:** $A^{-1} = \operatorname{adj}(A) / \det A$ with $\det A = ad - b^2$, NaN where $A$ is
not positive definite ($a \le 0$ or $\det A \le 0$), so that a caller's finiteness check
catches it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

#: Matrices up to this size get the closed forms; larger ones ``jnp.linalg`` (LAPACK).
CLOSED_FORM_MAX = 2


def _check(a: jax.Array, name: str) -> int:
    k = a.shape[-1]
    if a.shape != (k, k):
        raise ValueError(f"{name} takes one (k, k) matrix (vmap it for a batch), got shape {a.shape}")
    return k


def eigh(a: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Eigenvalues and eigenvectors of the symmetric ``(k, k)`` matrix ``a``: ``(w, v)`` with
    ``a ≈ v @ diag(w) @ v.T``, ``v`` orthogonal (column ``j`` the eigenvector of ``w[j]``).

    ``a`` is symmetrised, ``(a + a.T) / 2``, as ``jnp.linalg.eigh`` does. For ``k <= 2`` the
    eigenvalues are unordered; otherwise ``jnp.linalg.eigh``'s (ascending). Vmap it for a batch."""
    a = jnp.asarray(a)
    k = _check(a, "eigh")
    if k > CLOSED_FORM_MAX:
        return jnp.linalg.eigh(a)
    a = 0.5 * (a + a.T)
    if k == 1:
        return a[0], jnp.ones((1, 1), a.dtype)
    x, b, d = a[0, 0], a[0, 1], a[1, 1]
    zero = b == 0
    theta = (d - x) / (2.0 * jnp.where(zero, 1.0, b))
    t = jnp.where(theta == 0, 1.0, jnp.sign(theta) / (jnp.abs(theta) + jnp.hypot(theta, 1.0)))
    t = jnp.where(zero, 0.0, t)
    c = 1.0 / jnp.sqrt(1.0 + t * t)
    s = t * c
    w = jnp.stack([x - t * b, d + t * b])
    v = jnp.stack([jnp.stack([c, s]), jnp.stack([-s, c])])
    return w, v


def spd_inv(a: jax.Array) -> jax.Array:
    """``a^{-1}`` for a symmetric positive definite ``(k, k)`` ``a``; for ``k <= 2`` NaN where
    ``a`` is not positive definite (otherwise ``jnp.linalg.inv``)."""
    a = jnp.asarray(a)
    k = _check(a, "spd_inv")
    if k > CLOSED_FORM_MAX:
        return jnp.linalg.inv(a)
    if k == 1:
        return jnp.where(a > 0, 1.0 / a, jnp.nan)
    x, b, d = a[0, 0], 0.5 * (a[0, 1] + a[1, 0]), a[1, 1]
    det = x * d - b * b
    det = jnp.where((x > 0) & (det > 0), det, jnp.nan)
    return jnp.stack([jnp.stack([d, -b]), jnp.stack([-b, x])]) / det


def spd_solve(a: jax.Array, rhs: jax.Array) -> jax.Array:
    """``a^{-1} rhs`` for a symmetric positive definite ``(k, k)`` ``a`` and ``(k,)`` or
    ``(k, m)`` ``rhs``; for ``k <= 2`` NaN where ``a`` is not positive definite (otherwise
    ``jnp.linalg.solve``)."""
    a = jnp.asarray(a)
    k = _check(a, "spd_solve")
    if k > CLOSED_FORM_MAX:
        return jnp.linalg.solve(a, rhs)
    return spd_inv(a) @ rhs
