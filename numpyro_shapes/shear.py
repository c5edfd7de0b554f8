r"""Lensing of ellipticity, shear estimators, and the multiplicative/additive shear biases.

Ellipticity is the distortion $e$ (GalSim's ``Shear(e1=, e2=)``), written as a complex number
$e = e_1 + i e_2$, and $g = g_1 + i g_2$ is the reduced shear. The lensed ellipticity of a
source with intrinsic ellipticity $e_s$ is (Seitz & Schneider 1997; the paper's section 5)

$$
e = \frac{e_s + 2g + g^2 e_s^*}{D}, \qquad D = 1 + |g|^2 + 2\,\mathrm{Re}(g\,e_s^*),
$$

with inverse $e_s = \mathrm{lens}(e, -g)$ and Jacobian determinant
$|\partial e/\partial e_s| = \left[(1 - |g|^2)/D\right]^3$ (derived in the *Shear bias* page).

**Estimators.** From a catalogue of ellipticities $\hat e_k$ (raw or bias-corrected),

$$
\hat g = \frac{\langle \hat e - b \rangle}{R}, \qquad R = 2\left(1 - \langle e_{s,\parallel}^2\rangle\right),
$$

where $e_{s,\parallel}$ is the intrinsic component along the shear: $R = 2(1 - \langle|e_s|^2\rangle/2)$
for an isotropic 2-D population (a ring: $2(1 - |e_s|^2/2)$), and $R = 2(1 - \mathrm{Var}\,e_1)$
for the paper's 1-D population (the *variance* of ``EllipticityPrior1D``, which is not its
parameter $\sigma_e^2$). $b$ is nothing (raw), the per-galaxy bias $b(\hat e_k)$
(per-galaxy correction) or the bias at the truth $b(e_k)$, whose average is the global
correction $\langle b(e)\rangle_S$. Failed fits are excluded and counted, never averaged.

**Shear bias** $\langle\hat g_i\rangle = (\delta_{ij} + m_{ij})\,g_j + c_i$ is measured by
:func:`multiplicative_bias` (a per-galaxy linear fit over simulations that share galaxies
and noise) and predicted from the bias functions by :func:`predicted_bias`,

$$
m_{ij} = \frac{1}{R}\left\langle \frac{\partial b_i[\Theta(\Theta_s, g)]}{\partial g_j}\Big|_{g=0}\right\rangle_S,
\qquad c_i = \frac{1}{R}\langle b_i(\Theta_s)\rangle_S ,
$$

with the derivative taken by autodiff through :func:`lens` and any bias function
``bias_fn(e) -> b``.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._xla import jit
from .bias import Corrected, noise_bias
from .distributions import EllipticityPrior, EllipticityPrior1D
from .errors import ShapesShapeError, ShapesValueError, check_ellipticity, check_integer, check_positive, is_concrete
from .models import galaxy_model
from .render import flux_from_peak

__all__ = [
    "lens",
    "unlens",
    "lens_jacobian_det",
    "lensed_log_prob",
    "responsivity",
    "responsivity_ring",
    "responsivity_prior",
    "responsivity_1d",
    "ring_mean_e1",
    "mean_e1_1d",
    "prior_quadrature_1d",
    "quantile_population_1d",
    "ShearEstimate",
    "estimate",
    "corrected_ellipticity",
    "ShearBias",
    "multiplicative_bias",
    "PredictedBias",
    "predicted_bias",
    "calibrate",
    "galaxy_bias_fn",
]

Array = jax.Array


# --------------------------------------------------------------------------------------
# Lensing
# --------------------------------------------------------------------------------------


def _check_pair(e_name: str, e: Any, g: Any) -> tuple[Array, Array]:
    """Validate an ellipticity and a shear (concrete values only) and that they broadcast."""
    e = jnp.asarray(e, dtype=jnp.result_type(float))
    g = jnp.asarray(g, dtype=jnp.result_type(float))
    check_ellipticity(e_name, e)
    check_ellipticity("g", g)
    try:
        jnp.broadcast_shapes(e.shape, g.shape)
    except ValueError:
        raise ShapesShapeError(f"{e_name} of shape {e.shape} and g of shape {g.shape} do not broadcast") from None
    return e, g


def _denominator(e: Array, g: Array) -> Array:
    """$D = 1 + |g|^2 + 2\\,\\mathrm{Re}(g e^*)$."""
    return 1.0 + jnp.sum(g**2, axis=-1) + 2.0 * jnp.sum(g * e, axis=-1)


def lens(e_s: Array, g: Array) -> Array:
    r"""Lensed distortion $e = (e_s + 2g + g^2 e_s^*) / (1 + |g|^2 + 2\,\mathrm{Re}(g e_s^*))$.

    Args:
        e_s: intrinsic ellipticities ``(..., 2)`` with ``|e_s| < 1``.
        g: reduced shear ``(..., 2)`` with ``|g| < 1`` (broadcast against ``e_s``).

    Returns:
        ``(..., 2)`` lensed ellipticities. Pure ``jnp``: jit/vmap/grad-able.

    Raises:
        ShapesValueError: a concrete ``|e_s| >= 1``, ``|g| >= 1`` or a NaN.
        ShapesShapeError: no trailing axis of length 2, or shapes that do not broadcast.
    """
    return _lens(*_check_pair("e_s", e_s, g))


@functools.partial(jit, inline_when_traced=True)
def _lens(e_s: Array, g: Array) -> Array:
    """:func:`lens` of checked arrays (one compiled program when called on concrete arrays)."""
    a, b = e_s[..., 0], e_s[..., 1]
    g1, g2 = g[..., 0], g[..., 1]
    re_g2, im_g2 = g1**2 - g2**2, 2.0 * g1 * g2  # g^2
    num1 = a + 2.0 * g1 + re_g2 * a + im_g2 * b  # Re(e_s + 2g + g^2 e_s*)
    num2 = b + 2.0 * g2 + im_g2 * a - re_g2 * b  # Im(...)
    den = _denominator(e_s, g)
    return jnp.stack([num1 / den, num2 / den], axis=-1)


def unlens(e: Array, g: Array) -> Array:
    r"""Intrinsic ellipticity from the lensed one: $e_s = \mathrm{lens}(e, -g)$ (the exact inverse).

    Args:
        e: lensed ellipticities ``(..., 2)``, ``|e| < 1``.
        g: reduced shear ``(..., 2)``, ``|g| < 1``.

    Returns:
        ``(..., 2)`` intrinsic ellipticities.
    """
    e, g = _check_pair("e", e, g)
    return lens(e, -g)


def lens_jacobian_det(e_s: Array, g: Array) -> Array:
    r"""Jacobian determinant of the lensing map, $|\partial e/\partial e_s| = \left[(1-|g|^2)/D\right]^3$.

    $D = 1 + |g|^2 + 2\,\mathrm{Re}(g e_s^*)$. The map is the projective action
    $(1, e_s) \mapsto L(1, e_s)/D$ of the linear map $Q \mapsto AQA^T$ on the moment matrix
    ($\det L = (\det A)^3 = (1-|g|^2)^3$), whose Jacobian is $\det L / D^3$. The inverse map's
    determinant at the lensed $e$ is ``lens_jacobian_det(e, -g)`` $= [D/(1-|g|^2)]^3$.

    Args:
        e_s: intrinsic ellipticities ``(..., 2)``.
        g: reduced shear ``(..., 2)``.

    Returns:
        ``(...)`` determinants (positive: lensing preserves orientation).
    """
    e_s, g = _check_pair("e_s", e_s, g)
    return ((1.0 - jnp.sum(g**2, axis=-1)) / _denominator(e_s, g)) ** 3


def lensed_log_prob(prior: Any, e: Array, g: Array) -> Array:
    r"""Density of lensed ellipticities, $\log p(e \mid g) = \log p_s(e_s) + \log|\partial e_s/\partial e|$.

    With $e_s = \mathrm{lens}(e, -g)$ and $|\partial e_s/\partial e| = [(1-|g|^2)/D']^3$,
    $D' = 1 + |g|^2 - 2\,\mathrm{Re}(g e^*)$.

    Args:
        prior: a 2-D intrinsic distribution with ``log_prob`` (e.g.
            :class:`~numpyro_shapes.distributions.EllipticityPrior`).
        e: lensed ellipticities ``(..., 2)``.
        g: reduced shear ``(..., 2)``.

    Returns:
        ``(...)`` log densities over $(e_1, e_2)$.
    """
    e, g = _check_pair("e", e, g)
    return prior.log_prob(lens(e, -g)) + jnp.log(lens_jacobian_det(e, -g))


# --------------------------------------------------------------------------------------
# Responsivities and exact finite-shear responses
# --------------------------------------------------------------------------------------


def responsivity(mean_sq_modulus: Any) -> Array:
    r"""Shear responsivity of an isotropic 2-D population, $R = 2(1 - \langle|e_s|^2\rangle/2)$.

    From $e_1 = (a + G)/(1 + Ga)$ with $G = 2g/(1+g^2)$ (exact, for $g$ along $e_1$) one has
    $\langle e_1\rangle = 2g(1 - \langle a^2\rangle) + O(g^3)$ and, by isotropy,
    $\langle a^2\rangle = \langle|e_s|^2\rangle/2$. Estimating $\langle|e|^2\rangle$ from
    *measured* ellipticities adds the noise variance: use the intrinsic value.

    Args:
        mean_sq_modulus: $\langle|e_s|^2\rangle$ in $[0, 1)$.
    """
    v = jnp.asarray(mean_sq_modulus, dtype=jnp.result_type(float))
    if is_concrete(v) and not np.all((np.asarray(v) >= 0) & (np.asarray(v) < 1)):
        raise ShapesValueError(f"mean_sq_modulus must lie in [0, 1), got {np.asarray(v).ravel()[:5].tolist()}")
    return 2.0 * (1.0 - 0.5 * v)


def responsivity_ring(e_mod: Any) -> Array:
    r"""Ring-test responsivity $R = 2(1 - |e_s|^2/2)$ (the paper's 2-D estimator).

    Args:
        e_mod: the ring's $|e_s|$ in $[0, 1)$.
    """
    e_mod = jnp.asarray(e_mod, dtype=jnp.result_type(float))
    if is_concrete(e_mod) and not np.all((np.asarray(e_mod) >= 0) & (np.asarray(e_mod) < 1)):
        raise ShapesValueError(f"e_mod must lie in [0, 1), got {np.asarray(e_mod).ravel()[:5].tolist()}")
    return responsivity(e_mod**2)


def responsivity_prior(sigma_e: Any) -> Array:
    r"""Responsivity of a population drawn from :class:`~numpyro_shapes.distributions.EllipticityPrior`:
    $R = 2(1 - \mathrm{E}|e|^2/2)$ with the prior's exact $\mathrm{E}|e|^2$.

    Args:
        sigma_e: the prior's $\sigma_e > 0$.
    """
    return responsivity(EllipticityPrior(sigma_e).mean_sq_modulus)


def responsivity_1d(sigma_e: Any) -> Array:
    r"""1-D responsivity $R = 2(1 - \mathrm{Var}\,e_1)$ for the paper's 1-D population.

    The population is $e_1 \sim$ :class:`~numpyro_shapes.distributions.EllipticityPrior1D`
    $(\sigma_e)$, $e_2 = 0$, sheared along $e_1$. The exact 1-D lensing is
    $e = (x + G)/(1 + xG)$, $G = 2g/(1+g^2)$, so $\langle e\rangle = 2g(1 - \langle x^2\rangle) + O(g^3)$.
    The paper prints $2(1 - \sigma_e^2)$ with "$\sigma_e^2$ the variance"; for this prior the
    variance is *not* $\sigma_e^2$ (0.0724 vs 0.09 at $\sigma_e = 0.3$), and using the parameter
    would bias $\hat g$ by $m \approx +0.02$.

    Args:
        sigma_e: the prior's parameter $\sigma_e > 0$.
    """
    return 2.0 * (1.0 - EllipticityPrior1D(sigma_e).variance)


def _big_g(g: Array) -> Array:
    """$G = 2g/(1+g^2)$: the distortion of a round source lensed by real $g$."""
    return 2.0 * g / (1.0 + g**2)


def ring_mean_e1(e_mod: Any, g: Any) -> Array:
    r"""Exact ring average $\langle e_1\rangle$ of a ring $|e_s|=\varepsilon$ lensed by real $g$ (along $e_1$).

    With $G = 2g/(1+g^2)$, $e_1 = (a+G)/(1+Ga)$ and $\langle(1 + G\varepsilon\cos\phi)^{-1}\rangle_\phi
    = (1 - G^2\varepsilon^2)^{-1/2}$,

    $$
    \langle e_1\rangle = \frac{1}{G}\left[1 - \frac{1 - G^2}{\sqrt{1 - G^2\varepsilon^2}}\right]
    = 2g\left(1 - \frac{\varepsilon^2}{2}\right)\left[1 - g^2\,\frac{(1-\varepsilon^2)(2-3\varepsilon^2)}{2-\varepsilon^2} + O(g^4)\right],
    $$

    evaluated in the cancellation-free form $G\,(1 - \varepsilon^2/(1+s))/s$,
    $s = \sqrt{1 - G^2\varepsilon^2}$. A ring of ``n`` evenly spaced angles reproduces it up to
    terms of order $(G\varepsilon)^n$.

    Args:
        e_mod: $\varepsilon = |e_s| \in [0, 1)$.
        g: real shear along $e_1$, $|g| < 1$.
    """
    eps = jnp.asarray(e_mod, dtype=jnp.result_type(float))
    g = jnp.asarray(g, dtype=jnp.result_type(float))
    if is_concrete(eps, g):
        if not np.all((np.asarray(eps) >= 0) & (np.asarray(eps) < 1)):
            raise ShapesValueError(f"e_mod must lie in [0, 1), got {np.asarray(eps).ravel()[:5].tolist()}")
        if not np.all(np.abs(np.asarray(g)) < 1):
            raise ShapesValueError(f"g must satisfy |g| < 1, got {np.asarray(g).ravel()[:5].tolist()}")
    big = _big_g(g)
    s = jnp.sqrt(1.0 - big**2 * eps**2)
    return big * (1.0 - eps**2 / (1.0 + s)) / s


def prior_quadrature_1d(sigma_e: Any, n: int = 64) -> tuple[Array, Array]:
    r"""Gauss–Legendre rule for averages over the 1-D prior: $\langle f\rangle \approx \sum_k w_k f(x_k)$.

    $w_k \propto \omega_k\,p(x_k)$ with the Legendre weights $\omega_k$ on $(-1, 1)$ and
    $p$ the :class:`~numpyro_shapes.distributions.EllipticityPrior1D` density, normalised to
    $\sum_k w_k = 1$ (the density is smooth, so the rule converges exponentially in ``n`` for
    smooth $f$; ``n`` should resolve the width $\sigma_e$).

    Args:
        sigma_e: the prior's $\sigma_e > 0$.
        n: number of nodes (>= 2).

    Returns:
        tuple: ``(nodes, weights)`` -- ``(n, 2)`` ellipticities $(x_k, 0)$ and ``(n,)`` weights.
    """
    check_integer("n", n, minimum=2)
    x, w = np.polynomial.legendre.leggauss(int(n))
    x = jnp.asarray(x)
    w = jnp.asarray(w) * jnp.exp(EllipticityPrior1D(sigma_e).log_prob(x))
    return jnp.stack([x, jnp.zeros_like(x)], axis=-1), w / jnp.sum(w)


def quantile_population_1d(sigma_e: Any, n: int) -> Array:
    r"""A stratified 1-D population: $x_k = F^{-1}((k + \tfrac12)/n)$ of the 1-D prior, $e_2 = 0$.

    Equal-weight and symmetric ($x_{n-1-k} = -x_k$, so 90°-rotated pairs are built in); its
    sample averages of smooth functions converge much faster than random draws. The inverse
    CDF is found by 80 bisection steps (to rounding).

    Args:
        sigma_e: the prior's $\sigma_e > 0$.
        n: number of galaxies (>= 1).

    Returns:
        ``(n, 2)`` ellipticities sorted by $e_1$.
    """
    check_integer("n", n, minimum=1)
    prior = EllipticityPrior1D(sigma_e)
    q = (jnp.arange(int(n)) + 0.5) / n

    def step(bounds, _):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        below = prior.cdf(mid) < q
        return (jnp.where(below, mid, lo), jnp.where(below, hi, mid)), None

    (lo, hi), _ = jax.lax.scan(step, (-jnp.ones_like(q), jnp.ones_like(q)), None, length=80)
    x = 0.5 * (lo + hi)
    x = 0.5 * (x - x[::-1])  # exact symmetry
    return jnp.stack([x, jnp.zeros_like(x)], axis=-1)


def mean_e1_1d(sigma_e: Any, g: Any, *, n: int = 96) -> Array:
    r"""Exact $\langle e_1\rangle$ of the 1-D prior population lensed by real $g$ (quadrature).

    Symmetrising $e = (x + G)/(1 + xG)$ over $\pm x$ gives
    $\langle e\rangle = G\,\langle (1 - x^2)/(1 - G^2x^2)\rangle
    = G(1 - \langle x^2\rangle) + G^3(\langle x^2\rangle - \langle x^4\rangle) + O(G^5)$, so
    $\hat g = \langle e\rangle/R = g\,[1 + g^2(4(\langle x^2\rangle - \langle x^4\rangle)/(1 - \langle x^2\rangle) - 1) + O(g^4)]$.

    Args:
        sigma_e: the prior's $\sigma_e$.
        g: real shear along $e_1$, $|g| < 1$.
        n: quadrature nodes (:func:`prior_quadrature_1d`).
    """
    g = jnp.asarray(g, dtype=jnp.result_type(float))
    if is_concrete(g) and not np.all(np.abs(np.asarray(g)) < 1):
        raise ShapesValueError(f"g must satisfy |g| < 1, got {np.asarray(g).ravel()[:5].tolist()}")
    nodes, w = prior_quadrature_1d(sigma_e, n)
    x2 = nodes[:, 0] ** 2
    big = _big_g(g)[..., None]
    return big[..., 0] * jnp.sum(w * (1.0 - x2) / (1.0 - big**2 * x2), axis=-1)


# --------------------------------------------------------------------------------------
# Estimators
# --------------------------------------------------------------------------------------


class ShearEstimate(NamedTuple):
    """A shear estimate from a catalogue of ellipticities.

    Attributes:
        g: ``(2,)`` $\\hat g = \\langle \\hat e - b\\rangle / R$.
        stderr: ``(2,)`` its standard error (from the scatter between independent groups).
        responsivity: the $R$ used.
        n_used: galaxies averaged.
        n_failed: galaxies excluded (failed fits), never averaged.
    """

    g: Array
    stderr: Array
    responsivity: Array
    n_used: Array
    n_failed: Array


@functools.partial(jit, static_argnames=("group_size",), inline_when_traced=True)
def _clustered_mean(y: Array, w: Array, group_size: int) -> tuple[Array, Array, Array]:
    r"""Mean of rows ``y (n, k)`` over rows with ``w = 1``, and its standard error.

    Groups of ``group_size`` consecutive rows are the independent units (a ring, a rotated
    pair, an antithetic noise pair). With group totals $S_G$ and counts $N_G$, the mean is the
    ratio $\bar y = \sum S_G / \sum N_G$ and its (linearised) variance
    $\frac{G}{G-1}\sum_G (S_G - \bar y N_G)^2 / (\sum N_G)^2$ over the $G$ non-empty groups.
    Returns ``(mean, stderr, n_groups)``.
    """
    n, k = y.shape
    wf = w.astype(y.dtype)
    yw = jnp.where(w[:, None], y, 0.0) * wf[:, None]
    s = yw.reshape(n // group_size, group_size, k).sum(axis=1)
    cnt = wf.reshape(n // group_size, group_size).sum(axis=1)
    tot = jnp.sum(cnt)
    mean = jnp.sum(s, axis=0) / tot
    n_groups = jnp.sum(cnt > 0)
    resid = s - mean[None, :] * cnt[:, None]
    var = n_groups / jnp.maximum(n_groups - 1, 1) * jnp.sum(resid**2, axis=0) / tot**2
    err = jnp.where(n_groups > 1, jnp.sqrt(var), jnp.nan)
    return mean, err, n_groups


def _check_group_size(group_size: Any, n: int) -> int:
    if int(group_size) != group_size or group_size < 1 or n % int(group_size):
        raise ShapesValueError(f"group_size must be a positive integer dividing the number of galaxies ({n}), got {group_size!r}")
    return int(group_size)


def _check_responsivity(r: Any) -> Array:
    r = jnp.asarray(r, dtype=jnp.result_type(float))
    if r.shape != ():
        raise ShapesShapeError(f"responsivity must be a scalar, got shape {r.shape}")
    check_positive("responsivity", r)
    return r


def _check_rows_finite(name: str, y: Any, used: Any) -> None:
    """Raise if a concrete ``y[..., 2]`` has a non-finite value in a used row."""
    if not is_concrete(y, used):
        return
    bad = np.asarray(used) & ~np.all(np.isfinite(np.asarray(y)), axis=-1)
    if np.any(bad):
        raise ShapesValueError(
            f"{name} has {int(bad.sum())} non-finite rows among the galaxies used; mark failed fits "
            "with valid= (e.g. fit.converged or corrected.valid) so they are excluded"
        )


def estimate(
    e: Array,
    responsivity: Any,
    *,
    valid: Array | None = None,
    bias: Array | None = None,
    group_size: int = 1,
) -> ShearEstimate:
    r"""Shear from a catalogue: $\hat g = \langle \hat e_k - b_k\rangle_{\mathrm{valid}} / R$.

    * raw: ``bias=None``;
    * per-galaxy corrected, $\langle\hat e - b(\hat e)\rangle$: pass the corrected
      ellipticities (:func:`corrected_ellipticity`) or ``bias`` = the per-galaxy terms;
    * globally corrected, $\langle\hat e\rangle - \langle b(e_s)\rangle_S$: ``bias`` = the
      ``(2,)`` population-averaged bias (or the ``(n, 2)`` biases at the truth, which average
      to it).

    Args:
        e: ``(n, 2)`` measured ellipticities.
        responsivity: $R > 0$, e.g. :func:`responsivity_ring`, :func:`responsivity_1d`.
        valid: ``(n,)`` boolean, True for galaxies to use (default: all, and then every row
            must be finite). Excluded rows may hold NaN.
        bias: ``(2,)`` or ``(n, 2)`` subtracted before averaging.
        group_size: consecutive galaxies forming one independent unit (a ring, rotated pairs)
            for the standard error; must divide ``n``.

    Returns:
        :class:`ShearEstimate`.

    Raises:
        ShapesShapeError: ``e`` not ``(n, 2)``, or ``valid``/``bias`` not matching it.
        ShapesValueError: $R \le 0$, a NaN among the used galaxies, bad ``group_size``.
    """
    e = jnp.asarray(e, dtype=jnp.result_type(float))
    if e.ndim != 2 or e.shape[-1] != 2:
        raise ShapesShapeError(f"e must be (n, 2) ellipticities, got shape {e.shape}")
    n = e.shape[0]
    r = _check_responsivity(responsivity)
    gs = _check_group_size(group_size, n)
    valid = _valid_mask(valid, (n,))
    y = e
    if bias is not None:
        bias = jnp.asarray(bias, dtype=e.dtype)
        if bias.shape not in ((2,), (n, 2)):
            raise ShapesShapeError(f"bias must be (2,) or ({n}, 2), got shape {bias.shape}")
        y = e - bias
    _check_rows_finite("e - bias" if bias is not None else "e", y, valid)
    mean, err, _ = _clustered_mean(y, valid, gs)
    n_used = jnp.sum(valid)
    return ShearEstimate(mean / r, err / r, r, n_used, n - n_used)


def _valid_mask(valid: Any, shape: tuple[int, ...]) -> Array:
    if valid is None:
        return jnp.ones(shape, dtype=bool)
    v = jnp.asarray(valid)
    if v.shape != shape:
        raise ShapesShapeError(f"valid must have shape {shape}, got {v.shape}")
    return v.astype(bool)


def corrected_ellipticity(corrected: Corrected, *, e_fixed: Any = (0.0, 0.0)) -> Array:
    """``(n, 2)`` ellipticities of a :class:`~numpyro_shapes.bias.Corrected` (1-D fits: the
    fixed component from ``e_fixed``); NaN rows where the correction is not valid.

    Args:
        corrected: the output of :func:`~numpyro_shapes.bias.correct`.
        e_fixed: the fixed ``(e1, e2)`` of a 1-D fit.

    Raises:
        ShapesValueError: no ellipticity among the corrected parameters.
    """
    names = list(corrected.names)
    est = corrected.estimate
    fixed = jnp.broadcast_to(jnp.asarray(e_fixed, dtype=est.dtype), (est.shape[0], 2))
    cols = []
    for i, (vec, comp) in enumerate((("e[0]", "e1"), ("e[1]", "e2"))):
        j = names.index(vec) if vec in names else (names.index(comp) if comp in names else None)
        cols.append(fixed[:, i] if j is None else est[:, j])
    if all(c not in names for c in ("e[0]", "e[1]", "e1", "e2")):
        raise ShapesValueError(f"corrected has no ellipticity parameter (names: {corrected.names})")
    return jnp.where(corrected.valid[:, None], jnp.stack(cols, axis=-1), jnp.nan)


# --------------------------------------------------------------------------------------
# Measured m and c
# --------------------------------------------------------------------------------------


class ShearBias(NamedTuple):
    r"""Measured shear bias $\langle\hat g_i\rangle = (\delta_{ij} + m_{ij})g_j + c_i$, with errors.

    Entries that the simulated shears cannot determine are NaN: $m_{i2}$ when every $g_2 = 0$
    (the ring test's "$m_{22}$ by construction"), $c$ when no intercept was fitted.

    Attributes:
        m: ``(2, 2)`` $m_{ij}$.
        c: ``(2,)`` $c_i$.
        m_err: ``(2, 2)`` standard errors (scatter between independent groups).
        c_err: ``(2,)``.
        m_ref: ``(2, 2)`` the same fit to the ``reference`` catalogue (NaN without one). With the
            noise-free lensed ellipticities as reference, ``m - m_ref`` is the noise-induced part
            and ``m_ref`` the exact shape-noise/non-linear-response part of this sample.
        c_ref: ``(2,)``.
        dm_err: ``(2, 2)`` standard error of ``m - m_ref``: common galaxies and noise cancel.
        dc_err: ``(2,)``.
        n_used: galaxies used (valid at every shear).
        n_failed: galaxies excluded.
        n_groups: independent groups behind the errors.
    """

    m: Array
    c: Array
    m_err: Array
    c_err: Array
    m_ref: Array
    c_ref: Array
    dm_err: Array
    dc_err: Array
    n_used: Array
    n_failed: Array
    n_groups: Array


def multiplicative_bias(
    g: Any,
    e: Array,
    responsivity: Any,
    *,
    valid: Array | None = None,
    reference: Array | None = None,
    group_size: int = 1,
    intercept: bool | None = None,
) -> ShearBias:
    r"""Measure $m_{ij}$, $c_i$ by a per-galaxy least-squares fit over simulations at several shears.

    The same galaxies (and, ideally, the same noise) are simulated at every shear $g^{(s)}$, so
    each galaxy $k$ gives its own fit $\hat e_k^{(s)}/R = (I + m_k)\,g^{(s)} + c_k$, which is
    linear in the data: $\beta_k = X^{+} \hat e_k / R$ with design rows $X_s = (g^{(s)}_1, g^{(s)}_2, 1)$.
    Then $m = \langle m_k\rangle$, $c = \langle c_k\rangle$ (equal to the fit of the mean
    estimator $\hat g^{(s)}$) and the errors come from the scatter of group means, so shape noise
    and noise common to the shears cancel. With two shears $\pm g$ this is
    $m = (\hat g(+g) - \hat g(-g))/2g - 1$, $c = (\hat g(+g) + \hat g(-g))/2$; with a single shear
    (a ring test) no intercept is fitted and $m_{i1} = \langle\hat e_i\rangle/(R g_1) - \delta_{i1}$.

    Args:
        g: ``(S, 2)`` shears (concrete).
        e: ``(S, n, 2)`` measured ellipticities of the same ``n`` galaxies at each shear
            (``(n, 2)`` when ``S = 1``).
        responsivity: $R > 0$.
        valid: ``(S, n)`` or ``(n,)`` booleans; a galaxy is used only if valid at every shear.
        reference: like ``e``: a second catalogue of the same galaxies (e.g. the noise-free
            lensed ellipticities, or another estimator on the same fits); gives ``m_ref`` and the
            error of the difference ``dm_err``.
        group_size: consecutive galaxies forming one independent unit (must divide ``n``).
        intercept: fit $c$; default when there are more shears than shear columns.

    Returns:
        :class:`ShearBias`.

    Raises:
        ShapesValueError: shears that do not determine the fit, NaN among used galaxies.
        ShapesShapeError: mismatched shapes.
    """
    g = np.asarray(g, dtype=float)
    if g.ndim == 1:
        g = g[None]
    if g.ndim != 2 or g.shape[-1] != 2:
        raise ShapesShapeError(f"g must be (S, 2) shears, got shape {g.shape}")
    check_ellipticity("g", g)
    n_shear = g.shape[0]
    e = jnp.asarray(e, dtype=jnp.result_type(float))
    if e.ndim == 2:
        e = e[None]
    if e.ndim != 3 or e.shape[0] != n_shear or e.shape[-1] != 2:
        raise ShapesShapeError(f"e must be (S, n, 2) with S = {n_shear} shears, got shape {e.shape}")
    n = e.shape[1]
    r = _check_responsivity(responsivity)
    gs = _check_group_size(group_size, n)
    if valid is None:
        used = jnp.ones((n,), dtype=bool)
    else:
        v = jnp.asarray(valid).astype(bool)
        if v.shape == (n,):
            used = v
        elif v.shape == (n_shear, n):
            used = jnp.all(v, axis=0)
        else:
            raise ShapesShapeError(f"valid must have shape ({n},) or ({n_shear}, {n}), got {v.shape}")
    cols = [j for j in range(2) if np.any(g[:, j] != 0)]
    if not cols:
        raise ShapesValueError("g must contain at least one non-zero shear")
    if intercept is None:
        intercept = n_shear > len(cols)
    x = np.concatenate([g[:, cols], np.ones((n_shear, 1))], axis=1) if intercept else g[:, cols]
    if np.linalg.matrix_rank(x) < x.shape[1]:
        raise ShapesValueError(
            f"the {n_shear} shears do not determine m{' and c' if intercept else ''}: "
            f"need {x.shape[1]} linearly independent rows (g1, g2{', 1' if intercept else ''}), got g = {g.tolist()}"
        )
    xp = jnp.asarray(np.linalg.pinv(x))  # (p, S)

    def coefficients(cat: Array, name: str) -> Array:
        bad_rows = ~jnp.all(jnp.isfinite(cat), axis=(0, 2))
        if is_concrete(bad_rows, used) and np.any(np.asarray(bad_rows) & np.asarray(used)):
            raise ShapesValueError(
                f"{name} has {int(np.sum(np.asarray(bad_rows) & np.asarray(used)))} galaxies with non-finite values "
                "among those used; mark failed fits with valid="
            )
        beta = jnp.einsum("ps,sni->npi", xp, jnp.where(used[None, :, None], cat, 0.0) / r)
        return beta.reshape(n, -1)  # (n, p*2): row p*2 + i

    beta = coefficients(e, "e")
    mean, err, n_groups = _clustered_mean(beta, used, gs)
    p = x.shape[1]

    def unpack(vec: Array, subtract_identity: bool) -> tuple[Array, Array]:
        b = vec.reshape(p, 2)
        m = jnp.full((2, 2), jnp.nan)
        for k, j in enumerate(cols):
            m = m.at[:, j].set(b[k] - (jnp.eye(2)[:, j] if subtract_identity else 0.0))
        c = b[-1] if intercept else jnp.full((2,), jnp.nan)
        return m, c

    m, c = unpack(mean, True)
    m_err, c_err = unpack(err, False)
    nan2, nan22 = jnp.full((2,), jnp.nan), jnp.full((2, 2), jnp.nan)
    m_ref, c_ref, dm_err, dc_err = nan22, nan2, nan22, nan2
    if reference is not None:
        ref = jnp.asarray(reference, dtype=e.dtype)
        if ref.ndim == 2:
            ref = ref[None]
        if ref.shape != e.shape:
            raise ShapesShapeError(f"reference must have the shape of e {e.shape}, got {ref.shape}")
        beta_ref = coefficients(ref, "reference")
        mean_ref, _, _ = _clustered_mean(beta_ref, used, gs)
        _, derr, _ = _clustered_mean(beta - beta_ref, used, gs)
        m_ref, c_ref = unpack(mean_ref, True)
        dm_err, dc_err = unpack(derr, False)
    n_used = jnp.sum(used)
    return ShearBias(m, c, m_err, c_err, m_ref, c_ref, dm_err, dc_err, n_used, n - n_used, n_groups)


# --------------------------------------------------------------------------------------
# Predicted m and c
# --------------------------------------------------------------------------------------


class PredictedBias(NamedTuple):
    r"""Shear bias predicted from a bias function.

    Attributes:
        m: ``(2, 2)`` $m_{ij} = R^{-1}\langle\partial b_i/\partial g_j\rangle_S$.
        c: ``(2,)`` $c_i = R^{-1}\langle b_i(e_s)\rangle_S$.
    """

    m: Array
    c: Array


def predicted_bias(
    bias_fn: Callable[[Array], Array],
    e_s: Array,
    responsivity: Any,
    *,
    weights: Array | None = None,
) -> PredictedBias:
    r"""Predicted $m_{ij}$ and $c_i$ from the bias of the ellipticity estimator (paper eq. 1Dm and its 2-D form).

    Linearising $b[\Theta(\Theta_s, g)]$ about $g = 0$ in $\langle\hat g\rangle = g + \langle b\rangle_S/R$,

    $$
    m_{ij} = \frac{1}{R}\left\langle \frac{\partial b_i}{\partial\Theta_k}\frac{\partial\Theta_k}{\partial g_j}\right\rangle_S
           = \frac{1}{R}\left\langle \frac{\partial}{\partial g_j} b_i\big(\mathrm{lens}(e_s, g)\big)\Big|_{g=0}\right\rangle_S,
    \qquad c_i = \frac{1}{R}\langle b_i(e_s)\rangle_S .
    $$

    In 1-D with $R = 2(1 - \mathrm{Var}\,e_1)$ this is the paper's
    $m = \tfrac12(1-\sigma_e^2)^{-1}\langle \partial b/\partial\Theta_i\,\partial\Theta_i/\partial g\rangle_S$;
    on a ring with $R = 2(1 - |e_s|^2/2)$ it is the paper's $m_{11}$. Every other parameter of
    the galaxy that follows $e$ (e.g. the flux at fixed peak brightness) is inside ``bias_fn``.

    Args:
        bias_fn: ``b(e) -> (2,)`` bias of the estimator of $(e_1, e_2)$ at true ellipticity
            ``e`` (any order: first-order, total with prior, second-order), differentiable and
            vmappable; e.g. :func:`galaxy_bias_fn`.
        e_s: ``(n, 2)`` intrinsic ellipticities of the population (a sample, a ring, or
            quadrature nodes).
        responsivity: $R > 0$ of the estimator.
        weights: ``(n,)`` non-negative weights (quadrature); default equal.

    Returns:
        :class:`PredictedBias`.
    """
    e_s = jnp.asarray(e_s, dtype=jnp.result_type(float))
    if e_s.ndim != 2 or e_s.shape[-1] != 2:
        raise ShapesShapeError(f"e_s must be (n, 2), got shape {e_s.shape}")
    check_ellipticity("e_s", e_s)
    r = _check_responsivity(responsivity)
    if weights is None:
        w = jnp.full((e_s.shape[0],), 1.0 / e_s.shape[0])
    else:
        w = jnp.asarray(weights, dtype=e_s.dtype)
        if w.shape != (e_s.shape[0],):
            raise ShapesShapeError(f"weights must have shape ({e_s.shape[0]},), got {w.shape}")
        if is_concrete(w) and (not np.all(np.asarray(w) >= 0) or not np.sum(np.asarray(w)) > 0):
            raise ShapesValueError("weights must be >= 0 with a positive sum")
        w = w / jnp.sum(w)

    def one(es: Array) -> tuple[Array, Array]:
        def lensed_bias(gv: Array) -> Array:
            return bias_fn(lens(es, gv))

        zero = jnp.zeros(2, dtype=es.dtype)
        return bias_fn(es), jax.jacfwd(lensed_bias)(zero)

    b0, db = jit(jax.vmap(one))(e_s)
    m = jnp.einsum("n,nij->ij", w, db) / r
    c = jnp.einsum("n,ni->i", w, b0) / r
    return PredictedBias(m, c)


def calibrate(est: ShearEstimate, predicted: PredictedBias) -> ShearEstimate:
    r"""Global correction of a shear estimate with a predicted bias: $\hat g' = (I + m)^{-1}(\hat g - c)$.

    In a survey the true lensed ellipticities are unknown, so the global correction
    $\langle\hat e\rangle - \langle b\rangle_S$ becomes this calibration with the predicted
    $m$, $c$ (identical to first order in $m$). Standard errors are propagated linearly.

    Args:
        est: a :class:`ShearEstimate`.
        predicted: a :class:`PredictedBias` (finite entries).
    """
    a = jnp.linalg.inv(jnp.eye(2) + predicted.m)
    g = a @ (est.g - predicted.c)
    err = jnp.sqrt(jnp.einsum("ij,j->i", a**2, est.stderr**2))
    return est._replace(g=g, stderr=err)


def galaxy_bias_fn(
    noise_sigma: Any,
    *,
    free: str = "e",
    prior: Any = None,
    terms: str = "total",
    size: float = 1.2,
    peak: float = 1.0,
    model: Callable = galaxy_model,
    **model_kwargs: Any,
) -> Callable[[Array], Array]:
    r"""First-order bias function $b(e)$ of the MLE/MAP of the paper's galaxy, for :func:`predicted_bias`.

    The galaxy at true ellipticity $e$ has size $r$ = ``size`` and flux
    $S_T(e) = \pi r^2\sqrt{1-|e|^2}\,I_0$ (peak brightness ``peak``, as in
    :data:`numpyro_shapes.sims.PAPER`); it is fitted with $S_T$ fixed at that true value (the
    paper's "true (lensed) size and flux are known"). So $\Theta = (e, S_T(e))$ and the flux's
    dependence on the lensed $e$ is part of $\partial\Theta/\partial g$.

    Args:
        noise_sigma: pixel noise $\sigma_n$.
        free: ``"e"`` (2-D fit) or ``"e1"``/``"e2"`` (1-D fit; the other component is fixed at
            its true value).
        prior: the fit's prior (``None``: MLE).
        terms: ``"total"`` (noise + prior terms: the MAP's bias) or ``"noise"``.
        size: $r$.
        peak: $I_0$.
        model: the NumPyro model (default :func:`~numpyro_shapes.models.galaxy_model`).
        **model_kwargs: further fixed model arguments.

    Returns:
        ``bias_fn(e) -> (2,)``, jit/vmap/jacfwd-able (0 in a fixed component).
    """
    if terms not in ("total", "noise"):
        raise ShapesValueError(f"terms must be 'total' or 'noise', got {terms!r}")
    if free not in ("e", "e1", "e2"):
        raise ShapesValueError(f"free must be 'e', 'e1' or 'e2', got {free!r}")
    check_positive("noise_sigma", noise_sigma)

    def bias_fn(e: Array) -> Array:
        flux = flux_from_peak(e, size, peak)
        params = {"e": e} if free == "e" else {free: e[0 if free == "e1" else 1]}
        t = noise_bias(
            model, params, noise_sigma=noise_sigma, flux=flux, size=size, prior=prior, free=free, e_fixed=e, **model_kwargs
        )
        vec = t.first_order + t.prior if terms == "total" else t.first_order
        out = []
        for i, (vname, cname) in enumerate((("e[0]", "e1"), ("e[1]", "e2"))):
            name = vname if vname in t.names else cname
            out.append(vec[t.names.index(name)] if name in t.names else jnp.zeros((), e.dtype))
        return jnp.stack(out)

    return bias_fn
