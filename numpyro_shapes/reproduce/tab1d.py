r"""Tabulated one-parameter fitter and bias terms: the paper's "gridded likelihood", made exact.

The ellipticity simulations of the paper (§3.3, §4.2) fit one ellipticity component with the
size and flux fixed at the truth. The mean image is then $\mu(e) = S\,u(e)$ with $u$ the
unit-flux pixel-integrated model, and the log posterior of a stamp $d$ with pixel noise $\sigma$
is, up to a constant,

$$
\log p(e \mid d) = \frac{S\,d\cdot u(e) - \tfrac12 S^2\,|u(e)|^2}{\sigma^2} + \log p(e),
\qquad \log p(e) = \log(1-e^2) - \frac{e^2}{2\sigma_e^2} - \log Z \quad\text{(MAP; flat for the MLE).}
$$

**The table.** Nodes are uniform in $t = \operatorname{artanh} e$: $t_g = -T + g\,\Delta t$,
$T = \operatorname{artanh} e_\mathrm{max}$, so the cell half-width in $e$ is
$\approx \tfrac12(1-e^2)\Delta t$. $u$ is analytic in $e$ with its nearest singularities at
$e = \pm 1$ (where $\det Q = 0$), so its Taylor series about $e_g$ converges with ratio
$|\delta|/(1-|e_g|) \lesssim \Delta t$ *uniformly* in the cell, up to the edge. At every node
the Taylor coefficients $c_k(e_g) = u^{(k)}(e_g)/k!$, $k = 0..K$, are computed exactly from the
package renderer (:func:`numpyro_shapes.render.gaussian_image`, Taylor mode with
``jax.experimental.jet``), with one Gauss–Legendre order adequate up to $e_\mathrm{max}$
(:func:`~numpyro_shapes.render.quad_order_for` at $|e| = e_\mathrm{max}$ along the component:
8 for $e_1$, whose narrow axis is integrated exactly by erf, 46 for $e_2$). With $\Delta t = 0.02$
and $K = 8$ the truncation error is $\sim \Delta t^{K+1} \approx 5\times10^{-16}$ of the peak
pixel (``tests/test_reproduce_tab1d.py`` checks $\le 10^{-12}$ at random $e$, up to $e_\mathrm{max}$).
Precomputed per node: the coefficients of $|u(e_g+\delta)|^2$ as a polynomial in $\delta$,
$q_j = \sum_{a+b=j} c_a\cdot c_b$ ($j \le 2K$).

**The fit.** (1) Global search: $\log p$ at every node with one matrix product,
$S\,D\,c_0^\top - \tfrac12 S^2 |c_0|^2$, for a chunk of stamps $D$; the best node and the best
other local maximum of the node values (at least three nodes away) are both refined, and the
higher refined density wins (the paper's multi-modal low-S/N likelihoods). (2) Refinement:
safeguarded Newton with backtracking on the local polynomial
$\log p(e_g + \delta) = [S\sum_k (d\cdot c_k)\delta^k - \tfrac12 S^2\sum_j q_j\delta^j]/\sigma^2 + \log p(e)$
(the prior exact, with analytic derivatives), re-centred on the cell that contains the iterate
when it leaves its cell. Statuses (:class:`~numpyro_shapes.fit.FitStatus`): ``ON_BOUNDARY``
when the winning node is an outermost node $\pm e_\mathrm{max}$ or the refined mode has
$|e| > e_\mathrm{max}$ (the default $e_\mathrm{max} = 0.999$ is
:func:`~numpyro_shapes.fit.fit_map`'s ``1 - boundary`` and its outermost edge probe: the
likelihood still rising toward $|e| \to 1$, the paper's "needle"; flagged, not fitted);
``NON_FINITE`` for a stamp with NaN/inf pixels (the others are untouched);
``NOT_A_MAXIMUM`` if $-\partial^2_e\log p \le 0$ at the end point; ``CONVERGED`` when the Newton
decrement $\lambda^2 = (\partial_e\log p)^2 / (-\partial^2_e\log p) < 10^{-16}$ (as ``fit_map``);
otherwise ``MAX_ITERATIONS``. One compilation serves every S/N, flux, MLE and MAP (noise sigma,
flux and the prior enter as traced arguments).

**Bias terms.** Every one-parameter term of :func:`numpyro_shapes.bias.second_order_gaussian` is
a rational function of the pixel sums $S_{ab} = \sum_p \mu^{(a)}_p\mu^{(b)}_p/\sigma^2$ and of the
prior's derivatives $\ell_k = L_p^{(k)}$ (exact, analytic). With $\mu = S u$,
$S_{ab} = (S/\sigma)^2\,\bar S_{ab}$, $\bar S_{ab} = \sum_p u^{(a)}_p u^{(b)}_p$: so the
first-order terms are exactly $\propto(\sigma/S)^2$ and the second-order terms
$\propto(\sigma/S)^4$. :func:`build_bias_table` computes $\bar S_{ab}$ and its derivatives
$\bar S_{ab}^{(j)} = \sum_i \binom{j}{i}\sum_p u^{(a+i)}_p u^{(b+j-i)}_p$, $j \le m = K - 4$, at
the nodes from the fitting table's exact Taylor coefficients (no further renderer calls), and
interpolates each cell by the two-point Hermite polynomial of degree $2m+1$ matching all of
them at both ends; :func:`bias_1d` evaluates it and then the exact closed forms of
:func:`~numpyro_shapes.bias.second_order_gaussian`, with the prior's derivatives analytic.
The interpolation error is $\sim [\Delta t/4]^{2m+2}$ relative (same convergence argument), far
below the exact engine's own rounding: ``tests/test_reproduce_tab1d.py`` finds agreement with
:func:`~numpyro_shapes.bias.second_order_bias` to $\lesssim 3\times10^{-10}$ relative, up to
$e_\mathrm{max}$, at several $\sigma/S$.

**Throughput**: tens of thousands of fits per second on one thread, ten times the fast fitter
(measured in ``docs/performance.md``).
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache, partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import jet

from .._xla import jit
from ..bias import PixelSums, second_order_gaussian
from ..distributions import EllipticityPrior1D
from ..errors import ShapesShapeError, ShapesValueError, check_positive, require_x64
from ..fit import FitStatus, _freeze, _stable_key
from ..render import gaussian_image, quad_order_for
from .. import sims

__all__ = [
    "Table1D",
    "build_table",
    "Fit1D",
    "fit_1d",
    "BiasTable1D",
    "build_bias_table",
    "Bias1D",
    "bias_1d",
    "unit_image",
    "taylor_coefficients",
]

#: Default outermost node: fit_map's ``1 - boundary`` (boundary = 1e-3) and its outermost edge probe.
E_MAX = 0.999
#: Default node spacing in t = artanh(e) of the fitting table.
SPACING = 0.02
#: Default Taylor order of the fitting table.
ORDER = 8
#: Convergence threshold on the Newton decrement (as fit_map's default ``tol``).
TOL = 1e-16


def _check_component(component) -> int:
    if component not in (1, 2) or isinstance(component, bool):
        raise ShapesValueError(f"component must be 1 (fit e1) or 2 (fit e2), got {component!r}")
    return int(component)


def _grid(e_max: float, spacing: float) -> tuple[np.ndarray, float, float]:
    """Nodes tanh(t_g), t_g = -T + g Δt with T = artanh(e_max) and Δt ≈ spacing (T/Δt integer)."""
    if not (0.0 < float(e_max) < 1.0):
        raise ShapesValueError(f"e_max must lie in (0, 1), got {e_max!r}")
    check_positive("spacing", spacing)
    t_max = math.atanh(float(e_max))
    half = max(1, int(math.ceil(t_max / float(spacing))))
    dt = t_max / half
    t = -t_max + dt * np.arange(2 * half + 1)
    return np.tanh(t), dt, t_max


def unit_image(x: jax.Array, component: int, setup: sims.Setup, quad_order: int) -> jax.Array:
    r"""$u(x)$: the setup's unit-flux pixel-integrated galaxy with component ``component`` = x, the other 0."""
    zero = jnp.zeros_like(x)
    e = jnp.stack([x, zero] if component == 1 else [zero, x])
    # plain autodiff of the formula: taylor_coefficients differentiates it with jet
    return gaussian_image(e, setup.size, 1.0, shape=setup.shape, psf_sigma=setup.psf_sigma,
                          pixel_scale=setup.pixel_scale, quad_order=quad_order, custom_derivatives=False)


def taylor_coefficients(nodes: jax.Array, component: int, setup: sims.Setup, quad_order: int, order: int) -> jax.Array:
    r"""``(G, order + 1, P)``: $c_k(e_g) = u^{(k)}(e_g)/k!$ by Taylor-mode AD (``jax.experimental.jet``)."""
    fact = jnp.asarray([math.factorial(k) for k in range(order + 1)], dtype=jnp.float64)

    def one(x):
        f = lambda y: unit_image(y, component, setup, quad_order).ravel()  # noqa: E731
        y0, ys = jet.jet(f, (x,), ((jnp.ones_like(x),) + (jnp.zeros_like(x),) * (order - 1),))
        return jnp.stack([y0, *ys]) / fact[:, None]

    key = _stable_key(_freeze(("reproduce.tab1d.taylor_coefficients", component, setup, quad_order, order)))
    return jit(jax.vmap(one), store_key=key)(jnp.asarray(nodes, dtype=jnp.float64))


def _default_quad_order(component: int, setup: sims.Setup, e_max: float) -> int:
    e = [e_max, 0.0] if component == 1 else [0.0, e_max]
    worst = np.array([e, [-v for v in e]])
    return quad_order_for(worst, np.full(2, setup.size), psf_sigma=setup.psf_sigma, pixel_scale=setup.pixel_scale)


# --------------------------------------------------------------------------------------
# The fitting table
# --------------------------------------------------------------------------------------


class Table1D(NamedTuple):
    r"""Taylor table of the unit-flux model along one ellipticity component.

    Attributes:
        component: 1 (fit $e_1$, $e_2 = 0$) or 2 (fit $e_2$, $e_1 = 0$).
        nodes: ``(G,)`` $e_g = \tanh t_g$, uniform in $t$.
        coef: ``(G, K+1, P)`` $c_k(e_g) = u^{(k)}(e_g)/k!$ at unit flux (``P = ny·nx``).
        sq: ``(G, 2K+1)`` coefficients of $|u(e_g+\delta)|^2$ in $\delta$, $q_j = \sum_{a+b=j} c_a\cdot c_b$.
        lo: ``(G,)`` cell lower edge minus the node, $\tanh(t_g - \Delta t/2) - e_g$.
        hi: ``(G,)`` cell upper edge minus the node.
        spacing: $\Delta t$ (node spacing in $t = \operatorname{artanh} e$).
        t_max: $T = \operatorname{artanh} e_\mathrm{max}$.
        e_max: outermost node.
        quad_order: Gauss–Legendre order of the renderer used.
        shape: stamp ``(ny, nx)``.
        setup: the :class:`~numpyro_shapes.sims.Setup` (size, PSF, pixel scale).
    """

    component: int
    nodes: jax.Array
    coef: jax.Array
    sq: jax.Array
    lo: jax.Array
    hi: jax.Array
    spacing: float
    t_max: float
    e_max: float
    quad_order: int
    shape: tuple
    setup: sims.Setup


def build_table(
    component: int = 1,
    *,
    setup: sims.Setup = sims.PAPER,
    e_max: float = E_MAX,
    spacing: float = SPACING,
    order: int = ORDER,
    quad_order: int | None = None,
) -> Table1D:
    """Tabulate the exact Taylor coefficients of the unit-flux model (see the module docstring).

    Args:
        component: 1 or 2.
        setup: stamp, size, PSF, pixel scale (default the paper's).
        e_max: outermost node, in (0, 1) (default 0.999, fit_map's boundary).
        spacing: node spacing in ``t = artanh(e)`` (default 0.02: 383 nodes).
        order: Taylor order ``K`` (default 8).
        quad_order: renderer order (default: adequate at ``|e| = e_max``).

    Returns:
        :class:`Table1D`.
    """
    require_x64("build_table")
    component = _check_component(component)
    if int(order) != order or order < 2:
        raise ShapesValueError(f"order must be an integer >= 2, got {order!r}")
    _grid(e_max, spacing)  # validates
    qo = _default_quad_order(component, setup, float(e_max)) if quad_order is None else int(quad_order)
    return _build_table(component, setup, float(e_max), float(spacing), int(order), qo)


@lru_cache(maxsize=16)
def _build_table(component: int, setup: sims.Setup, e_max: float, spacing: float, order: int, qo: int) -> Table1D:
    nodes, dt, t_max = _grid(e_max, spacing)
    coef = taylor_coefficients(nodes, component, setup, qo, order)
    c = np.asarray(coef)
    g, k1, _ = c.shape
    gram = np.einsum("gap,gbp->gab", c, c)
    sq = np.zeros((g, 2 * order + 1))
    for a in range(k1):
        for b in range(k1):
            sq[:, a + b] += gram[:, a, b]
    t = np.arctanh(nodes)
    lo = np.tanh(t - 0.5 * dt) - nodes
    hi = np.tanh(t + 0.5 * dt) - nodes
    return Table1D(component, jnp.asarray(nodes), coef, jnp.asarray(sq), jnp.asarray(lo), jnp.asarray(hi),
                   float(dt), float(t_max), float(e_max), qo, tuple(int(v) for v in setup.shape), setup)


class Fit1D(NamedTuple):
    """Per-stamp results of :func:`fit_1d` (``(n,)`` each).

    Attributes:
        e: the mode of the fitted component (NaN unless CONVERGED).
        status: :class:`~numpyro_shapes.fit.FitStatus` codes.
        log_density: log joint density at the end point (log likelihood with its Gaussian
            normalisation + log prior: ``Uniform(-1, 1)`` for the MLE, ``EllipticityPrior1D``
            for the MAP) — the same quantity as ``MapFit.log_density``.
        curvature: $-\\partial^2_e \\log p$ at the end point (the observed information).
    """

    e: jax.Array
    status: jax.Array
    log_density: jax.Array
    curvature: jax.Array

    @property
    def converged(self) -> jax.Array:
        """``(n,)`` boolean: status is CONVERGED."""
        return self.status == FitStatus.CONVERGED

    def status_counts(self) -> dict[str, int]:
        """How many stamps ended in each status."""
        s = np.asarray(self.status)
        return {st.name: int(np.sum(s == st.value)) for st in FitStatus}


def _horner(p: jax.Array, x: jax.Array):
    """``(p(x), p'(x), p''(x))`` for coefficients ``p[j]`` of ``x**j`` (last axis)."""
    b = p[..., -1]
    d1 = jnp.zeros_like(b * x)
    d2 = jnp.zeros_like(d1)
    for j in range(p.shape[-1] - 2, -1, -1):
        d2 = d2 * x + d1
        d1 = d1 * x + b
        b = b * x + p[..., j]
    return b, d1, 2.0 * d2


def _log_prior_terms(e, w_prior, inv2s2):
    """Unnormalised prior w·[log(1-e²) - e²/2σ_e²] and its first two derivatives (exact)."""
    one_m = 1.0 - e * e
    lp = jnp.where(one_m > 0, jnp.log(jnp.where(one_m > 0, one_m, 1.0)), -jnp.inf) - inv2s2 * e * e
    d1 = -2.0 * e / one_m - 2.0 * inv2s2 * e
    d2 = -2.0 * (1.0 + e * e) / one_m**2 - 2.0 * inv2s2
    return w_prior * lp, w_prior * d1, w_prior * d2


def _refine(d, sf, s2f, g0, w_prior, inv2s2, tab, n_inner: int, max_visits: int):
    """Newton on the local polynomials from node ``g0`` (one stamp). Returns (e, logp_unnorm, grad, hess, boundary)."""
    coef, sq, nodes, lo_all, hi_all, dt, t_max = tab
    n_nodes = nodes.shape[0]
    alphas = 2.0 ** -jnp.arange(6.0)

    def local(g, a, delta):
        e = nodes[g] + delta
        fa, ga, ha = _horner(a, delta)
        fq, gq, hq = _horner(sq[g], delta)
        fp, gp, hp = _log_prior_terms(e, w_prior, inv2s2)
        return sf * fa - 0.5 * s2f * fq + fp, sf * ga - 0.5 * s2f * gq + gp, sf * ha - 0.5 * s2f * hq + hp

    def inner(g, a, delta):
        w = hi_all[g] - lo_all[g]
        lo, hi = lo_all[g] - w, hi_all[g] + w

        def step(delta, _):
            f, gr, h = local(g, a, delta)
            newton = -gr / jnp.where(h < 0, h, -1.0)
            s = jnp.where(h < 0, newton, jnp.sign(gr) * w)
            s = jnp.clip(s, -w, w)
            trial = jnp.clip(delta + alphas * s, lo, hi)
            ft = local(g, a, trial)[0]
            j = jnp.argmax(jnp.where(jnp.isfinite(ft), ft, -jnp.inf))
            quadratic = (h < 0) & (jnp.abs(gr * s) < 1e-10 * jnp.maximum(1.0, jnp.abs(f)))
            better = ft[j] > f
            new = jnp.where(quadratic, trial[0], jnp.where(better, trial[j], delta))
            return jnp.where(jnp.isfinite(new), new, delta), None

        delta, _ = jax.lax.scan(step, delta, None, length=n_inner)
        return delta

    def cell_of(e):
        t = jnp.arctanh(jnp.clip(e, -1.0 + 1e-16, 1.0 - 1e-16))
        return jnp.clip(jnp.round((t + t_max) / dt).astype(jnp.int32), 0, n_nodes - 1), jnp.abs(t) > t_max + 0.5 * dt

    edge0 = (g0 == 0) | (g0 == n_nodes - 1)

    def cond(state):
        g, delta, visits, done, boundary = state
        return (~done) & (visits < max_visits)

    def body(state):
        g, delta, visits, done, boundary = state
        a = coef[g] @ d
        delta = inner(g, a, delta)
        w = hi_all[g] - lo_all[g]
        inside = (delta >= lo_all[g] - 0.05 * w) & (delta <= hi_all[g] + 0.05 * w)
        e = nodes[g] + delta
        g_new, beyond = cell_of(e)
        done_now = inside | beyond
        g_next = jnp.where(done_now, g, g_new)
        delta_next = jnp.where(done_now, delta, e - nodes[g_new])
        return g_next, delta_next, visits + 1, done_now, beyond

    init = (g0, jnp.zeros((), d.dtype), jnp.int32(0), edge0, edge0)
    g, delta, visits, done, boundary = jax.lax.while_loop(cond, body, init)
    a = coef[g] @ d
    f, gr, h = local(g, a, delta)
    e = nodes[g] + delta
    boundary = boundary | (jnp.abs(e) > nodes[-1])
    return e, f, gr, h, boundary, done


@partial(jit, static_argnames=("n_inner", "max_visits"))
def _fit_chunk(images, sigma, flux, w_prior, inv2s2, log_norm, coef, sq, nodes, lo, hi, dt, t_max, *, n_inner=10, max_visits=8):
    b, p = images.shape
    finite = jnp.all(jnp.isfinite(images), axis=1)
    d = jnp.where(finite[:, None], images, 0.0)
    sf = flux / sigma**2
    s2f = flux**2 / sigma**2
    # global search: log p at every node, one matrix product
    lp_nodes = _log_prior_terms(nodes, w_prior, inv2s2)[0]
    grid = sf[:, None] * (d @ coef[:, 0, :].T) - 0.5 * s2f[:, None] * sq[None, :, 0] + lp_nodes[None, :]
    grid = jnp.where(jnp.isfinite(grid), grid, -jnp.inf)
    g1 = jnp.argmax(grid, axis=1)
    pad = jnp.full((b, 1), -jnp.inf)
    left = jnp.concatenate([pad, grid[:, :-1]], axis=1)
    right = jnp.concatenate([grid[:, 1:], pad], axis=1)
    idx = jnp.arange(grid.shape[1])[None, :]
    peak = (grid >= left) & (grid >= right) & (jnp.abs(idx - g1[:, None]) > 2)
    masked = jnp.where(peak, grid, -jnp.inf)
    g2 = jnp.where(jnp.any(peak, axis=1), jnp.argmax(masked, axis=1), g1)
    tab = (coef, sq, nodes, lo, hi, dt, t_max)
    ref = partial(_refine, w_prior=w_prior, inv2s2=inv2s2, tab=tab, n_inner=n_inner, max_visits=max_visits)
    out = jax.vmap(lambda dd, a, c, gs: jax.vmap(lambda g: ref(dd, a, c, g))(gs))(d, sf, s2f, jnp.stack([g1, g2], axis=1).astype(jnp.int32))
    e, f, gr, h, boundary, done = out  # (b, 2) each
    score = jnp.where(jnp.isfinite(f), f, -jnp.inf)
    w = jnp.argmax(score, axis=1)
    pick = lambda x: jnp.take_along_axis(x, w[:, None], axis=1)[:, 0]  # noqa: E731
    e, f, gr, h, boundary, done = (pick(x) for x in (e, f, gr, h, boundary, done))
    curv = -h
    dec = gr * gr / jnp.where(curv > 0, curv, 1.0)
    ok = finite & jnp.isfinite(e) & jnp.isfinite(f) & jnp.isfinite(gr) & jnp.isfinite(h)
    status = jnp.where(
        ~ok, FitStatus.NON_FINITE,
        jnp.where(boundary, FitStatus.ON_BOUNDARY,
                  jnp.where(curv <= 0, FitStatus.NOT_A_MAXIMUM,
                            jnp.where(done & (dec < TOL), FitStatus.CONVERGED, FitStatus.MAX_ITERATIONS)))).astype(jnp.int32)
    # full log joint density: -|d - μ|²/2σ² - P log(√(2π)σ) + log prior (normalised)
    logp = f - 0.5 * jnp.sum(d * d, axis=1) / sigma**2 - p * jnp.log(jnp.sqrt(2.0 * jnp.pi) * sigma) + log_norm
    e_out = jnp.where(status == FitStatus.CONVERGED, e, jnp.nan)
    return e_out, status, jnp.where(finite, logp, jnp.nan), jnp.where(finite, curv, jnp.nan)


def _per_stamp(name: str, x, n: int) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim == 0:
        a = np.full(n, float(a))
    if a.shape != (n,):
        raise ShapesShapeError(f"{name} must be a scalar or have shape ({n},) (one per stamp), got {np.shape(x)}")
    return a


def _check_images(images, shape) -> np.ndarray:
    a = np.asarray(images, dtype=float)
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3 or tuple(a.shape[1:]) != tuple(shape) or a.shape[0] == 0:
        raise ShapesShapeError(f"images must have shape (n, {shape[0]}, {shape[1]}) (the table's stamp), got {np.shape(images)}")
    return a


def _prior_args(prior_sigma_e):
    if prior_sigma_e is None:
        return 0.0, 0.0, -math.log(2.0)  # Uniform(-1, 1): log density -log 2
    check_positive("prior_sigma_e", prior_sigma_e)
    s = float(prior_sigma_e)
    return 1.0, 0.5 / s**2, -float(EllipticityPrior1D(s).log_normalizer)


def fit_1d(
    table: Table1D,
    images: jax.Array,
    noise_sigma: jax.Array,
    *,
    flux: jax.Array,
    prior_sigma_e: float | None = None,
    batch_size: int = 4096,
) -> Fit1D:
    r"""MLE (``prior_sigma_e=None``) or MAP (``EllipticityPrior1D(prior_sigma_e)``) of one component.

    Same estimator as ``fit_map(galaxy_model, images, noise_sigma=σ, flux=S, free="e1"|"e2",
    prior=...)`` with the other component 0 and the size the setup's (see the module docstring
    for the algorithm and the statuses).

    Args:
        table: from :func:`build_table`.
        images: ``(n, ny, nx)`` stamps (``(ny, nx)`` is taken as one); NaN/inf stamps are
            flagged ``NON_FINITE``.
        noise_sigma: pixel noise (> 0), scalar or ``(n,)``.
        flux: fixed total flux (> 0), scalar or ``(n,)``.
        prior_sigma_e: $\sigma_e$ of the 1-D prior (MAP), or ``None`` (MLE).
        batch_size: stamps per compiled chunk (the last chunk is padded: one compilation).

    Returns:
        :class:`Fit1D`.

    Raises:
        ShapesShapeError: images not ``(n, ny, nx)`` with the table's stamp, or per-stamp
            arguments of the wrong length.
        ShapesValueError: ``noise_sigma``, ``flux``, ``prior_sigma_e`` or ``batch_size`` not > 0.
        ShapesPrecisionError: x64 is off.
    """
    require_x64("fit_1d")
    imgs = _check_images(images, table.shape)
    n = imgs.shape[0]
    check_positive("noise_sigma", noise_sigma)
    check_positive("flux", flux)
    sig = _per_stamp("noise_sigma", noise_sigma, n)
    flx = _per_stamp("flux", flux, n)
    if int(batch_size) != batch_size or batch_size < 1:
        raise ShapesValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
    w_prior, inv2s2, log_norm = _prior_args(prior_sigma_e)
    flat = imgs.reshape(n, -1)
    # chunk length: batch_size, or the next power of two >= n (>= 64) for small inputs, so
    # that few distinct shapes are ever compiled
    bs = min(int(batch_size), max(64, 1 << (n - 1).bit_length()))
    consts = (table.coef, table.sq, table.nodes, table.lo, table.hi, table.spacing, table.t_max)

    def chunk(start):
        sl = slice(start, start + bs)
        x, s, f = flat[sl], sig[sl], flx[sl]
        m = x.shape[0]
        if m < bs:  # pad (zeros, unit noise and flux: harmless) to reuse the compilation
            x = np.concatenate([x, np.zeros((bs - m, x.shape[1]))])
            s = np.concatenate([s, np.ones(bs - m)])
            f = np.concatenate([f, np.ones(bs - m)])
        out = _fit_chunk(jnp.asarray(x), jnp.asarray(s), jnp.asarray(f), w_prior, inv2s2, log_norm, *consts)
        return [np.asarray(o)[:m] for o in jax.block_until_ready(out)]

    starts = list(range(0, n, bs))
    if len(starts) == 1:
        parts = [chunk(0)]
    else:
        with ThreadPoolExecutor(max_workers=2) as pool:
            parts = list(pool.map(chunk, starts))
    e, status, logp, curv = (np.concatenate([p[i] for p in parts]) for i in range(4))
    return Fit1D(e, status, logp, curv)


# --------------------------------------------------------------------------------------
# Bias terms
# --------------------------------------------------------------------------------------

#: (a, b) of the pixel sums S_ab in PixelSums order (s00, s11, s12, s13, s22, s14, s23).
_PAIRS = ((0, 0), (1, 1), (1, 2), (1, 3), (2, 2), (1, 4), (2, 3))


class BiasTable1D(NamedTuple):
    r"""Unit-noise, unit-flux pixel sums $\bar S_{ab}(e)$ as piecewise two-point Hermite polynomials.

    Attributes:
        component: 1 or 2.
        nodes: ``(G,)`` $e_g$ (those of the :class:`Table1D` it was built from).
        poly: ``(G-1, 7, 2m+2)`` per cell, the coefficients of $\bar S_{ab}(e_c + y\,h_c)$ in
            $y \in [0, 1]$ for the pairs of :class:`~numpyro_shapes.bias.PixelSums`
            (``s00, s11, s12, s13, s22, s14, s23``).
        width: ``(G-1,)`` cell widths $h_c = e_{c+1} - e_c$.
        spacing: node spacing in $t$.
        t_max: $\operatorname{artanh} e_\mathrm{max}$.
        e_max: outermost node (beyond it the terms are NaN).
        prior_sigma_e: the MAP prior's $\sigma_e$, or ``NaN`` for the MLE (flat prior).
        quad_order: renderer order used.
    """

    component: int
    nodes: jax.Array
    poly: jax.Array
    width: jax.Array
    spacing: float
    t_max: float
    e_max: float
    prior_sigma_e: float
    quad_order: int


def _hermite_cells(alpha: np.ndarray, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two-point Hermite polynomials in y ∈ [0, 1] from Taylor coefficients ``alpha[g, ..., j]`` (j ≤ m) at the nodes.

    On cell c (nodes c, c+1; width h) the degree-(2m+1) polynomial $p(y) = \\sum_k p_k y^k$ with
    $p_k = \\alpha_{c,k} h^k$ for $k \\le m$ and, for $k > m$, the solution of
    $\\sum_k \\binom{k}{j} p_k = \\alpha_{c+1,j} h^j$ ($j \\le m$: the Taylor coefficients at $y = 1$).
    """
    m = alpha.shape[-1] - 1
    h = np.diff(nodes)
    hp = h[:, None] ** np.arange(m + 1)[None, :]  # (C, m+1)
    shape = (-1,) + (1,) * (alpha.ndim - 2) + (m + 1,)
    a = alpha[:-1] * hp.reshape(shape)
    b = alpha[1:] * hp.reshape(shape)
    lo = np.array([[math.comb(k, j) for k in range(m + 1)] for j in range(m + 1)], float)
    hi = np.array([[math.comb(k, j) for k in range(m + 1, 2 * m + 2)] for j in range(m + 1)], float)
    rhs = b - np.einsum("jk,...k->...j", lo, a)
    upper = np.einsum("kj,...j->...k", np.linalg.inv(hi), rhs)
    return np.concatenate([a, upper], axis=-1), h


def build_bias_table(
    component: int = 1,
    *,
    prior_sigma_e: float | None = None,
    setup: sims.Setup = sims.PAPER,
    e_max: float = E_MAX,
    n_nodes: int | None = None,
    table: Table1D | None = None,
) -> BiasTable1D:
    r"""Tabulate $\bar S_{ab}$ (σ = S = 1) for :func:`bias_1d` (see the module docstring).

    The sums and their derivatives up to order $m = K - 4$ at the nodes come from the exact
    Taylor coefficients of a :class:`Table1D` (:func:`build_table`, cached), so building costs
    no renderer evaluation beyond the fitting table's.

    Args:
        component: 1 or 2.
        prior_sigma_e: σ_e of the MAP's ``EllipticityPrior1D``, or ``None`` (MLE).
        setup: the simulation setup (default the paper's).
        e_max: outermost node (default 0.999).
        n_nodes: number of nodes (default: those of ``build_table``'s default spacing, 383).
        table: use this fitting table instead (its component, setup and grid).

    Returns:
        :class:`BiasTable1D`.
    """
    require_x64("build_bias_table")
    component = _check_component(component)
    if prior_sigma_e is not None:
        check_positive("prior_sigma_e", prior_sigma_e)
    if table is None:
        if n_nodes is None:
            spacing = SPACING
        else:
            if int(n_nodes) != n_nodes or n_nodes < 3:
                raise ShapesValueError(f"n_nodes must be an integer >= 3, got {n_nodes!r}")
            spacing = 2.0 * math.atanh(float(e_max)) / (int(n_nodes) - 1)
        table = build_table(component, setup=setup, e_max=e_max, spacing=spacing)
    elif table.component != component:
        raise ShapesValueError(f"table is for component {table.component}, not {component}")
    c = np.asarray(table.coef)
    kmax = c.shape[1] - 1
    m = kmax - 4
    if m < 1:
        raise ShapesValueError(f"the table's Taylor order must be >= 5 for the bias terms, got {kmax}")
    fact = np.array([math.factorial(k) for k in range(kmax + 1)], float)
    u = c * fact[None, :, None]  # u^(k)(e_g)
    gram = np.einsum("gap,gbp->gab", u, u)  # Σ_p u^(a) u^(b)
    alpha = np.zeros((c.shape[0], len(_PAIRS), m + 1))
    for s_i, (a, b) in enumerate(_PAIRS):
        for j in range(m + 1):  # Leibniz: S_ab^(j) = Σ_i C(j,i) Σ_p u^(a+i) u^(b+j-i)
            alpha[:, s_i, j] = sum(math.comb(j, i) * gram[:, a + i, b + j - i] for i in range(j + 1)) / math.factorial(j)
    nodes = np.asarray(table.nodes)
    poly, width = _hermite_cells(alpha, nodes)
    sig_e = float("nan") if prior_sigma_e is None else float(prior_sigma_e)
    return BiasTable1D(component, table.nodes, jnp.asarray(poly), jnp.asarray(width), table.spacing, table.t_max,
                       table.e_max, sig_e, table.quad_order)


class Bias1D(NamedTuple):
    r"""One-parameter bias terms at given $\hat e$ (``(n,)`` each), as :class:`~numpyro_shapes.bias.SecondOrderTerms`.

    Attributes:
        first: $b^{(1)} = -S_{12}/2F^2$.
        prior: $b^{(1)}_p = L_p'/F$ (0 for the MLE).
        intrinsic: $b^{(2)}$.
        intrinsic_prior: $b^{(2)}_p$.
        bias_on_bias: $b^{(1)}[b^{(1)}]$.
        bias_on_bias_prior: $b^{(1)}[b^{(1)}]_p$.
        fisher: $F = S_{11}$.
    """

    first: jax.Array
    prior: jax.Array
    intrinsic: jax.Array
    intrinsic_prior: jax.Array
    bias_on_bias: jax.Array
    bias_on_bias_prior: jax.Array
    fisher: jax.Array

    first_total = property(lambda self: self.first + self.prior, doc=r"$b^{(1)} + b^{(1)}_p$: first-order bias of the mode.")
    second_total = property(lambda self: self.intrinsic + self.intrinsic_prior, doc=r"$b^{(2)} + b^{(2)}_p$.")
    bias_on_bias_total = property(lambda self: self.bias_on_bias + self.bias_on_bias_prior, doc=r"$b^{(1)}[b^{(1)}] + b^{(1)}[b^{(1)}]_p$.")

    @property
    def residual_first_corrected(self) -> jax.Array:
        r"""Bias of $\hat\beta - b(\hat\beta)$ to $O(\nu^{-4})$: intrinsic minus bias-on-bias (prior parts included)."""
        return self.second_total - self.bias_on_bias_total

    @property
    def correction(self) -> jax.Array:
        r"""What the second-order transform subtracts: $b^{(1)} + b^{(2)} - b^{(1)}[b^{(1)}]$ (prior parts included)."""
        return self.first_total + self.residual_first_corrected

    def corrected(self, e: jax.Array, order: int) -> jax.Array:
        r"""$\hat e^{(1)} = \hat e - b^{(1)}_\mathrm{tot}(\hat e)$ (order 1) or $\hat e - $ :attr:`correction` (order 2), as ``bias.correct``."""
        if order not in (1, 2):
            raise ShapesValueError(f"order must be 1 or 2, got {order!r}")
        return e - (self.first_total if order == 1 else self.correction)


def _prior_derivs(e, sigma_e):
    r"""$(L_p', L_p'', L_p''')$ of $\log(1-e^2) - e^2/2\sigma_e^2$ (zeros for NaN σ_e: the MLE)."""
    one_m = 1.0 - e * e
    inv = 1.0 / sigma_e**2
    l1 = -2.0 * e / one_m - e * inv
    l2 = -2.0 * (1.0 + e * e) / one_m**2 - inv
    l3 = -4.0 * e * (3.0 + e * e) / one_m**3
    return l1, l2, l3


@jit
def _bias_eval(e, scale2, nodes, poly, width, dt, t_max, sigma_e, flat):
    n_cells = poly.shape[0]
    t = jnp.arctanh(jnp.clip(e, -1.0 + 1e-16, 1.0 - 1e-16))
    c = jnp.clip(jnp.floor((t + t_max) / dt).astype(jnp.int32), 0, n_cells - 1)
    y = (e - nodes[c]) / width[c]
    coeffs = poly[c]  # (n, 7, 2m+2)
    val = coeffs[..., -1]
    for j in range(coeffs.shape[-1] - 2, -1, -1):
        val = val * y[:, None] + coeffs[..., j]
    s = val * scale2[:, None]  # S_ab = (S/σ)² S̄_ab
    sums_ = PixelSums(*(s[:, i] for i in range(7)))
    l1, l2, l3 = _prior_derivs(e, jnp.where(flat, 1.0, sigma_e))
    zero = jnp.zeros_like(e)
    lp = jnp.where(flat, jnp.stack([zero, zero, zero]), jnp.stack([l1, l2, l3]))
    terms = jax.vmap(second_order_gaussian)(sums_, lp.T)
    bad = ~(jnp.abs(e) <= nodes[-1])
    nanif = lambda x: jnp.where(bad, jnp.nan, x)  # noqa: E731
    return tuple(nanif(x) for x in (terms.first_order, terms.prior, terms.intrinsic, terms.intrinsic_prior,
                                      terms.bias_on_bias, terms.bias_on_bias_prior, terms.fisher))


def bias_1d(btab: BiasTable1D, e: jax.Array, noise_sigma: jax.Array, *, flux: jax.Array) -> Bias1D:
    r"""All one-parameter bias terms at ``e`` for noise ``noise_sigma`` and fixed flux ``flux``.

    Equal (to the table's interpolation error, ≲1e-9 relative) to
    ``bias.second_order_bias(galaxy_model, {"e1"|"e2": e}, noise_sigma=σ, flux=S, free=...,
    prior=EllipticityPrior1D(σ_e) | None, quad_order=btab.quad_order)``. NaN where ``e`` is NaN
    or ``|e| > e_max``.

    Args:
        btab: from :func:`build_bias_table`.
        e: ``(n,)`` (or scalar) values of the fitted component.
        noise_sigma: pixel noise (> 0), scalar or ``(n,)``.
        flux: total flux (> 0), scalar or ``(n,)``.

    Returns:
        :class:`Bias1D` with ``(n,)`` arrays.
    """
    require_x64("bias_1d")
    ea = np.atleast_1d(np.asarray(e, dtype=float))
    if ea.ndim != 1:
        raise ShapesShapeError(f"e must be a scalar or 1-D, got shape {np.shape(e)}")
    n = ea.shape[0]
    check_positive("noise_sigma", noise_sigma)
    check_positive("flux", flux)
    sig = _per_stamp("noise_sigma", noise_sigma, n)
    flx = _per_stamp("flux", flux, n)
    flat = not math.isfinite(btab.prior_sigma_e)
    m = max(256, 1 << (n - 1).bit_length())  # pad to a power of two: few compiled shapes
    pad = lambda x, v: np.concatenate([x, np.full(m - n, v)])  # noqa: E731
    out = _bias_eval(jnp.asarray(pad(ea, 0.0)), jnp.asarray(pad((flx / sig) ** 2, 1.0)), btab.nodes, btab.poly, btab.width,
                     btab.spacing, btab.t_max, 1.0 if flat else btab.prior_sigma_e, flat)
    return Bias1D(*(np.asarray(o)[:n] for o in out))
