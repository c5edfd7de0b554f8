r"""The mode as a power series in the pixel noise, and its exact Gaussian expectation.

This is the engine behind the multivariate second-order bias
(:func:`numpyro_shapes.bias.multivariate_second_order`): pure ``jnp`` functions of the mean's
derivative tensors, no NumPyro.

**The expansion.** For Gaussian pixels $d_p = \mu_p(\theta_0) + r_p$, $r_p \sim N(0, 1/w_p)$,
and a log prior $\ell$, scale the noise by $t$ (so the prior's relative weight goes as $t^2$:
the Fisher information is $\propto t^{-2}$). The mode $\theta_0 + \delta(t)$ solves

$$
t\,\Psi_i(\delta) - \Phi_i(\delta) + t^2\,\ell_i(\theta_0 + \delta) = 0,\qquad
\Psi_i(\delta) = \sum_p w_p r_p\,\partial_i\mu_p(\theta_0+\delta),\quad
\Phi_i(\delta) = \sum_p w_p\,[\mu_p(\theta_0+\delta) - \mu_p(\theta_0)]\,\partial_i\mu_p(\theta_0+\delta),
$$

the gradient of the log posterior. With the Taylor polynomials of $\mu$ about $\theta_0$,
$\Psi_i(\delta) = \sum_{m=0}^{3}\frac{1}{m!} Z_{i a_1\ldots a_m}\delta_{a_1}\cdots\delta_{a_m}$ with the
random $Z_{iA} = \sum_p w_p r_p\,\mu_{p,iA}$, and $\Phi_i(\delta) = \sum_{m=1}^{4} C^{(m)}_{i a_1\ldots a_m}\delta_{a_1}\cdots\delta_{a_m}$
with deterministic pixel sums (``phi_coefficients``; $C^{(1)} = F$, the Fisher matrix).
Writing $\delta(t) = \sum_{n\ge1} t^n\delta_n$ and collecting $t^n$,

$$
F\,\delta_n = \Big[\textstyle\sum_m \tfrac{1}{m!}Z^{(m+1)}\!\circ\delta^m\Big]_{n-1}
 - \Big[\textstyle\sum_{m\ge2} C^{(m)}\!\circ\delta^m\Big]_{n}
 + \Big[\ell_i + \ell_{ia}\delta_a + \tfrac12\ell_{iab}\delta_a\delta_b\Big]_{n-2},
$$

where $[X\circ\delta^m]_N = \sum_{n_1+\cdots+n_m = N,\ n_j\ge1} X(\delta_{n_1},\ldots,\delta_{n_m})$: the
right side involves only $\delta_1, \ldots, \delta_{n-1}$, so the orders follow one by one
(``mode_series``). $\delta_n$ is a polynomial in the noise whose terms have the parity of $n$,
so at $t = 1$

$$
\mathbb E\,\hat\theta - \theta_0 = \underbrace{\mathbb E\,\delta_2}_{b^{(1)} + b^{(1)}_p,\ \propto\nu^{-2}}
 + \underbrace{\mathbb E\,\delta_4}_{b^{(2)} + b^{(2)}_p,\ \propto\nu^{-4}} + O(\nu^{-6}).
$$

**The expectation.** The noise enters only through the $Z$'s, i.e. through the whitened noise
$\xi = \sqrt{w}\,r \sim N(0, I_P)$ projected on the columns $\sqrt{w_p}\,\mu_{p,A}$. Every
term of $\delta_2$ and $\delta_4$ holds $Z^{(1)}, Z^{(2)}$ to any power but **at most one factor
of $Z^{(3)}$ or $Z^{(4)}$** ($Z^{(3)}$ first enters $\delta_3$, linearly, and $Z^{(4)}$ only
$\delta_4$, as $\tfrac16 Z^{(4)}\circ\delta_1^3$; no product of two of them reaches $t^4$). Let
$v = Q^\top\xi \sim N(0, I_D)$ with $Q$ an orthonormal basis of the span $V$ of the $|A| \le 2$
columns, $D = \min(P, k + k(k+1)/2)$. Then $Z^{(m)} = M_m^\top QQ^\top\xi + M_m^\top(I - QQ^\top)\xi$,
the second part independent of $v$ and of zero mean, so for a term $Z^{(m)} f(v)$

$$
\mathbb E\,[Z^{(m)} f(v)] = \mathbb E\,[(M_m^\top Q\,v)\, f(v)] :
$$

replacing $Z^{(3)}, Z^{(4)}$ by their conditional means $M_m^\top Q v$ leaves $\mathbb E\,\delta_2$
and $\mathbb E\,\delta_4$ exact. So $\delta_4 = q(v)$, $q$ an even polynomial of degree 4 in
$D$ variables ($D = 5$ for $k = 2$, $27$ for $k = 6$, against 14 and $\min(P, 209)$ for the
full span), whose expectation the rule ``even_quartic_expectation`` gives exactly from
$D^2 + D + 1$ values of $q$ (Isserlis' theorem, evaluated rather than enumerated).
"""

from __future__ import annotations

import itertools
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

__all__ = [
    "SeriesInputs",
    "phi_coefficients",
    "noise_basis",
    "mode_series",
    "even_quartic_expectation",
    "expected_mode_series",
    "n_distinct_multi_indices",
    "noise_dimension",
]

_LETTERS = "abcdefgh"


class SeriesInputs(NamedTuple):
    r"""Deterministic inputs of the mode's noise series at one parameter point.

    Attributes:
        phi: ``(C1, C2, C3, C4)``: $C^{(m)}$ of shape ``(k,) + (k,)*m``; $C^{(1)} = F$.
        z_maps: ``(B1, ..., B4)``: $Z^{(m)}(u) = B_m u$, $B_m$ of shape ``(k,)*m + (D,)``.
        ell: ``(l1, l2, l3)``: gradient, Hessian and third derivative of the log prior.
        fisher_inv: ``(k, k)`` $F^{-1}$.
    """

    phi: tuple
    z_maps: tuple
    ell: tuple
    fisher_inv: jax.Array


def n_distinct_multi_indices(k: int, max_order: int = 4) -> int:
    """Number of distinct symmetric multi-indices of orders 1..``max_order`` in ``k`` variables."""
    return sum(math.comb(k + m - 1, m) for m in range(1, max_order + 1))


#: Orders $|A|$ whose columns span the noise space the expectation needs (module docstring).
SPAN_ORDER = 2


def noise_dimension(n_pixels: int, k: int, span_order: int = SPAN_ORDER) -> int:
    r"""$D = \min(P, \#\{A : 1 \le |A| \le \text{span\_order}\})$: the reduced noise dimension."""
    return min(n_pixels, n_distinct_multi_indices(k, span_order))


def phi_coefficients(derivs: tuple, weight: jax.Array) -> tuple:
    r"""Coefficient tensors of $\Phi_i(\delta) = \sum_p w_p\,\Delta\mu_p(\delta)\,\partial_i\mu_p(\theta_0+\delta)$ to $\delta^4$.

    With $D_m = \partial^m\mu$ (``derivs[m-1]``, shape ``(P,) + (k,)*m``),
    $\Delta\mu = \sum_{m=1}^4 D_m\delta^m/m!$ and $\partial_i\mu(\theta_0+\delta) = \sum_{m=0}^3 D_{m+1,i}\delta^m/m!$:

    $$
    \begin{aligned}
    C^{(1)}_{ia} &= \textstyle\sum_p w\,\mu_{,a}\mu_{,i} = F_{ia},\qquad
    C^{(2)}_{iab} = \sum_p w\,\big(\tfrac12\mu_{,ab}\mu_{,i} + \mu_{,a}\mu_{,ib}\big),\\
    C^{(3)}_{iabc} &= \textstyle\sum_p w\,\big(\tfrac16\mu_{,abc}\mu_{,i} + \tfrac12\mu_{,ab}\mu_{,ic} + \tfrac12\mu_{,a}\mu_{,ibc}\big),\\
    C^{(4)}_{iabcd} &= \textstyle\sum_p w\,\big(\tfrac1{24}\mu_{,abcd}\mu_{,i} + \tfrac16\mu_{,abc}\mu_{,id} + \tfrac14\mu_{,ab}\mu_{,icd} + \tfrac16\mu_{,a}\mu_{,ibcd}\big).
    \end{aligned}
    $$

    The tensors are not symmetrised: only their contraction with $\delta(t)^{\otimes m}$ is used.
    No fifth derivative enters: it would multiply $\Delta\mu$'s $t^0$ term, which is zero.
    """
    d1, d2, d3, d4 = derivs
    e = lambda spec, *ops: jnp.einsum(spec, weight, *ops)  # noqa: E731
    c1 = e("p,pa,pi->ia", d1, d1)
    c2 = 0.5 * e("p,pab,pi->iab", d2, d1) + e("p,pa,pib->iab", d1, d2)
    c3 = e("p,pabc,pi->iabc", d3, d1) / 6 + 0.5 * e("p,pab,pic->iabc", d2, d2) + 0.5 * e("p,pa,pibc->iabc", d1, d3)
    c4 = (
        e("p,pabcd,pi->iabcd", d4, d1) / 24
        + e("p,pabc,pid->iabcd", d3, d2) / 6
        + 0.25 * e("p,pab,picd->iabcd", d2, d3)
        + e("p,pa,pibcd->iabcd", d1, d4) / 6
    )
    return c1, c2, c3, c4


def noise_basis(derivs: tuple, weight: jax.Array, span_order: int = SPAN_ORDER) -> tuple:
    r"""Maps $B_m$ with $\mathbb E[Z^{(m)}_A \mid u] = (B_m u)_A$, $u \sim N(0, I_D)$.

    $M_{pA} = \sqrt{w_p}\,\mu_{p,A}$. $Q$ (``(P, D)``, orthonormal, from an SVD) spans the
    columns with $|A| \le$ ``span_order``, $D$ = :func:`noise_dimension`, and
    $u = Q^\top\xi \sim N(0, I_D)$ for whitened noise $\xi \sim N(0, I_P)$. Then
    $B_m = M_m^\top Q$: exactly $Z^{(m)}$ for $m \le$ ``span_order``, its conditional mean given
    $u$ above it, which is all the expectations of :func:`expected_mode_series` need when
    ``span_order >= 2`` (module docstring). ``span_order = 4`` spans every column, so
    $B_m u = Z^{(m)}$ for all $m$ (the unreduced rule; for tests).
    """
    p, k = derivs[0].shape
    sw = jnp.sqrt(weight)
    cols = [(sw.reshape((p,) + (1,) * (m + 1)) * d).reshape(p, -1) for m, d in enumerate(derivs)]
    u_mat, _, _ = jnp.linalg.svd(jnp.concatenate(cols[:span_order], axis=1), full_matrices=False)
    q = u_mat[:, : noise_dimension(p, k, span_order)]  # (P, D)
    return tuple(jnp.einsum("p...,pd->...d", sw.reshape((p,) + (1,) * (m + 1)) * d, q) for m, d in enumerate(derivs))


def _compositions(total: int, parts: int):
    """Ordered tuples of ``parts`` positive integers summing to ``total``."""
    if parts == 0:
        return [()] if total == 0 else []
    return [c for c in itertools.product(range(1, total + 1), repeat=parts) if sum(c) == total]


def _contract(tensor: jax.Array, vectors) -> jax.Array:
    """``tensor[i, a1, ..., am] * v1[a1] * ... * vm[am]`` summed (leading index kept)."""
    m = len(vectors)
    idx = _LETTERS[:m]
    return jnp.einsum(f"i{idx}," + ",".join(idx), tensor, *vectors) if m else tensor


def _order_term(tensor: jax.Array, deltas: dict, order: int, degree: int, k: int) -> jax.Array:
    r"""$[X\circ\delta^{m}]_N$: the $t^N$ coefficient of $X(\delta(t), \ldots)$, ``m = degree``."""
    out = jnp.zeros(k, dtype=tensor.dtype)
    for comp in _compositions(order, degree):
        if all(c in deltas for c in comp):
            out = out + _contract(tensor, [deltas[c] for c in comp])
    return out


def mode_series(inputs: SeriesInputs, u: jax.Array, prior_weight: jax.Array = 1.0, n_orders: int = 4) -> tuple:
    r"""$(\delta_1, \ldots, \delta_{n})$ of the mode's expansion at noise $u$ (whitened, reduced).

    Args:
        inputs: :class:`SeriesInputs`.
        u: ``(D,)`` noise coordinates.
        prior_weight: multiplies the log prior (0: the MLE's series; 1: the MAP's).
        n_orders: number of orders (<= 4: the Taylor polynomials stop at $\mu^{(4)}$).

    Returns:
        tuple of ``(k,)`` arrays $\delta_1, \ldots, \delta_{n}$.
    """
    phi, ginv = inputs.phi, inputs.fisher_inv
    k = ginv.shape[0]
    zs = [b @ u for b in inputs.z_maps]  # Z^(1), ..., Z^(4)
    ell = [prior_weight * t for t in inputs.ell]
    deltas: dict = {}
    for n in range(1, n_orders + 1):
        c = jnp.zeros(k, dtype=ginv.dtype)
        for m in range(0, 4):  # t Psi: (1/m!) Z^(m+1) o delta^m at order n-1
            c = c + _order_term(zs[m], deltas, n - 1, m, k) / math.factorial(m)
        for m in range(2, 5):  # - Phi, beyond the Fisher term
            c = c - _order_term(phi[m - 1], deltas, n, m, k)
        for m in range(0, 3):  # t^2 ell'(theta0 + delta)
            c = c + _order_term(ell[m], deltas, n - 2, m, k) / math.factorial(m)
        deltas[n] = ginv @ c
    return tuple(deltas[n] for n in range(1, n_orders + 1))


def even_quartic_expectation(q: Callable[[jax.Array], Any], dim: int, dtype: Any = jnp.float64) -> Any:
    r"""$\mathbb E\,q(u)$, $u \sim N(0, I_D)$, exactly, for $q$ even of degree $\le 4$.

    With $q = c_0 + \sum_{i\le j} a_{ij}u_iu_j + \sum b_{ijkl}u_iu_ju_ku_l$,
    $\mathbb E\,q = c_0 + \sum_i a_{ii} + 3\sum_i b_{iiii} + \sum_{i<j} b_{iijj}$ (Isserlis), and

    $$
    q(e_i) = c_0 + a_{ii} + b_{iiii},\quad q(2e_i) = c_0 + 4a_{ii} + 16b_{iiii},\quad
    \tfrac12[q(e_i + e_j) + q(e_i - e_j)] = c_0 + a_{ii} + a_{jj} + b_{iiii} + b_{jjjj} + b_{iijj}
    $$

    (the odd-in-$u_j$ terms cancel in the pair). $D^2 + D + 1$ evaluations, vectorised.

    Args:
        q: function ``(D,) -> pytree`` of arrays, even and of degree <= 4 in ``u``.
        dim: $D$.
        dtype: dtype of the evaluation points.

    Returns:
        Any: ``E q(u)`` (same pytree structure as ``q``'s output).
    """
    eye = jnp.eye(dim, dtype=dtype)
    iu, ju = jnp.triu_indices(dim, 1)
    pts = jnp.concatenate([jnp.zeros((1, dim), dtype), eye, 2 * eye, eye[iu] + eye[ju], eye[iu] - eye[ju]])
    vals = jax.vmap(q)(pts)
    n_pairs = iu.shape[0]

    def combine(v):
        c0, g1, g2 = v[0], v[1 : 1 + dim], v[1 + dim : 1 + 2 * dim]
        hp, hm = v[1 + 2 * dim : 1 + 2 * dim + n_pairs], v[1 + 2 * dim + n_pairs :]
        b = (g2 - 4 * g1 + 3 * c0) / 12
        a = g1 - c0 - b
        bij = (hp + hm) / 2 - c0 - a[iu] - a[ju] - b[iu] - b[ju]
        return c0 + jnp.sum(a, axis=0) + 3 * jnp.sum(b, axis=0) + jnp.sum(bij, axis=0)

    return jax.tree_util.tree_map(combine, vals)


class ExpectedSeries(NamedTuple):
    r"""Exact expectations of the mode's second- and fourth-order terms.

    Attributes:
        first_noise: $\mathbb E\,\delta_2$ without the prior ($b^{(1)}$).
        first_total: $\mathbb E\,\delta_2$ with it ($b^{(1)} + b^{(1)}_p$).
        second_noise: $\mathbb E\,\delta_4$ without the prior ($b^{(2)}$).
        second_total: $\mathbb E\,\delta_4$ with it ($b^{(2)} + b^{(2)}_p$).
        fisher: ``(k, k)``.
        fisher_inv: ``(k, k)`` its inverse.
    """

    first_noise: jax.Array
    first_total: jax.Array
    second_noise: jax.Array
    second_total: jax.Array
    fisher: jax.Array
    fisher_inv: jax.Array


def series_inputs(derivs: tuple, weight: jax.Array, log_prior_derivs: tuple, span_order: int = SPAN_ORDER) -> SeriesInputs:
    """:class:`SeriesInputs` from ``derivs = (D1, .., D4)``, ``weight = 1/σ²`` and ``(l1, l2, l3)``."""
    phi = phi_coefficients(derivs, weight)
    return SeriesInputs(phi, noise_basis(derivs, weight, span_order), tuple(log_prior_derivs), jnp.linalg.inv(phi[0]))


def expected_mode_series(
    derivs: tuple, weight: jax.Array, log_prior_derivs: tuple, *, has_prior: bool = True, span_order: int = SPAN_ORDER
) -> ExpectedSeries:
    r"""$\mathbb E\,\delta_2$ and $\mathbb E\,\delta_4$, with and without the prior.

    Args:
        derivs: ``(D1, D2, D3, D4)``, $D_m$ of shape ``(P,) + (k,)*m``: the mean's derivatives.
        weight: ``(P,)`` $1/\sigma_p^2$ (0: masked pixel).
        log_prior_derivs: ``(l1, l2, l3)`` of shapes ``(k,)``, ``(k, k)``, ``(k, k, k)``.
        has_prior: ``False`` when the log prior is flat (an MLE): the series is then evaluated
            once, the "with prior" fields equal the others, and ``log_prior_derivs`` is ignored.
        span_order: see :func:`noise_basis` (2: the reduced, exact rule; 4: the full span).

    Returns:
        :class:`ExpectedSeries`.
    """
    inputs = series_inputs(derivs, weight, log_prior_derivs, span_order)
    dim = inputs.z_maps[0].shape[-1]

    def q(u):
        mle = mode_series(inputs, u, 0.0)
        if not has_prior:
            return jnp.stack([mle[1], mle[3]])
        mapx = mode_series(inputs, u, 1.0)
        return jnp.stack([mle[1], mapx[1], mle[3], mapx[3]])

    e = even_quartic_expectation(q, dim, dtype=weight.dtype)
    if not has_prior:
        return ExpectedSeries(e[0], e[0], e[1], e[1], inputs.phi[0], inputs.fisher_inv)
    return ExpectedSeries(e[0], e[1], e[2], e[3], inputs.phi[0], inputs.fisher_inv)
