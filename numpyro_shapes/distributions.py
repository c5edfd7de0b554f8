r"""Ellipticity priors on the unit disk, and the bijection NumPyro uses to sample them.

An ellipticity $e = (e_1, e_2)$ lives in the open unit disk $|e| < 1$. This module gives

* [`unit_disk`][numpyro_shapes.distributions.unit_disk], a NumPyro constraint
  ($\sum_i e_i^2 < 1$, ``event_dim = 1``), and
  [`RadialTanhTransform`][numpyro_shapes.distributions.RadialTanhTransform], the bijection
  $\mathbb{R}^2 \to$ disk that ``biject_to(unit_disk)`` returns, so NUTS and SVI work in an
  unconstrained space;
* [`UniformDisk`][numpyro_shapes.distributions.UniformDisk], the flat prior $1/\pi$ used
  for maximum-likelihood fits;
* [`EllipticityPrior`][numpyro_shapes.distributions.EllipticityPrior], the paper's
  two-component prior

  $$
  p(e_1, e_2 \mid \sigma_e) = \frac{1}{Z}\,(1 - |e|^2)\,
  \exp\!\left(-\frac{|e|^2}{2\sigma_e^2}\right), \qquad |e| < 1;
  $$

* [`EllipticityPrior1D`][numpyro_shapes.distributions.EllipticityPrior1D], the one-component
  version $p(e_1) \propto (1 - e_1^2)\exp(-e_1^2 / 2\sigma_e^2)$ on $(-1, 1)$.

Every density is normalised exactly in closed form, written through the moments

$$
m_n(x) = \int_0^1 s^n e^{-x s}\,ds, \qquad h_n(b) = \int_0^1 s^{2n} e^{-b s^2}\,ds,
$$

which are evaluated by their Taylor series for small arguments (where the closed forms
cancel catastrophically) and by the closed forms / upward recursion otherwise, so the
results are accurate to about $10^{-14}$ (relative, float64) for every $\sigma_e > 0$ and
differentiable in $\sigma_e$. Samplers are exact rejection schemes built from exact (inverse-CDF or
Box–Muller) proposals; nothing is approximated beyond floating-point rounding.

**Out-of-support policy.** ``log_prob`` returns $-\infty$ (never NaN) for $|e| \ge 1$
(and for a NaN value), with or without validation. When validation is on
(``validate_args=True``, or NumPyro's global default, which is *on* in NumPyro 0.22;
see ``numpyro.enable_validation``) NumPyro's ``validate_sample`` additionally issues its
``UserWarning`` ("Out-of-support values provided to log prob method") for concrete
values; pass ``validate_args=False`` to silence it.

Importing the module registers the bijection with NumPyro's ``biject_to`` registry and
changes no global configuration.
"""

from __future__ import annotations

import math
from functools import partial
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax, random
from jax.nn import softplus
from jax.scipy.special import erf
from numpyro.distributions import constraints
from numpyro.distributions.distribution import Distribution
from numpyro.distributions.transforms import ParameterFreeTransform, Transform, biject_to
from numpyro.distributions.util import validate_sample

from ._xla import jit
from .errors import ShapesShapeError, check_positive

__all__ = [
    "unit_disk",
    "RadialTanhTransform",
    "UniformDisk",
    "EllipticityPrior",
    "EllipticityPrior1D",
]

Array = jax.Array

# --------------------------------------------------------------------------------------
# Stable special moments
# --------------------------------------------------------------------------------------

#: Below this argument the moments are summed from their Taylor series.
_SERIES_BELOW = 2.0
#: Number of Taylor terms: 2^30 / 30! < 1e-23, far below float64 rounding.
_N_SERIES = 30


def _series_coeffs(denominator: Any, n_max: int) -> np.ndarray:
    """Matrix ``C[k, n] = 1 / (k! * denominator(k, n))`` of Taylor coefficients."""
    return np.array(
        [[1.0 / (math.factorial(k) * denominator(k, n)) for n in range(n_max + 1)] for k in range(_N_SERIES)]
    )


def _alternating_series(z: Array, coeffs: np.ndarray) -> Array:
    r"""$\sum_k C_{kn} (-z)^k$ for every column $n$; returns shape ``z.shape + (n_max+1,)``.

    The powers come from a cumulative product, so values and gradients are finite at $z = 0$.
    """
    factors = jnp.broadcast_to(-z[..., None], z.shape + (coeffs.shape[0] - 1,))
    powers = jnp.concatenate([jnp.ones(z.shape + (1,), z.dtype), jnp.cumprod(factors, axis=-1)], axis=-1)
    return powers @ jnp.asarray(coeffs, z.dtype)


@partial(jit, static_argnames=("n_max",))
def _exp_moments(x: Array, n_max: int) -> list[Array]:
    r"""$m_n(x) = \int_0^1 s^n e^{-x s} ds$ for $n = 0..n_\max$, for $x \ge 0$.

    Series: $m_n(x) = \sum_k (-x)^k / (k!\,(k + n + 1))$ for $x < 2$. Otherwise
    $m_0 = (1 - e^{-x})/x$ (via ``expm1``) and $m_{n+1} = ((n+1) m_n - e^{-x}) / x$,
    which loses at most about one digit at $x = 2$ and none as $x$ grows.
    """
    x = jnp.asarray(x, _float_dtype(x))
    small = x < _SERIES_BELOW
    xs = jnp.where(small, x, 0.0)  # double-where: each branch only sees safe inputs
    xc = jnp.where(small, _SERIES_BELOW, x)
    ex = jnp.exp(-xc)
    closed = [-jnp.expm1(-xc) / xc]
    for n in range(n_max):
        closed.append(((n + 1) * closed[-1] - ex) / xc)
    series = _alternating_series(xs, _series_coeffs(lambda k, n: k + n + 1, n_max))
    return [jnp.where(small, series[..., n], closed[n]) for n in range(n_max + 1)]


@partial(jit, static_argnames=("n_max",))
def _gauss_moments(b: Array, n_max: int) -> list[Array]:
    r"""$h_n(b) = \int_0^1 s^{2n} e^{-b s^2} ds$ for $n = 0..n_\max$, for $b \ge 0$.

    Series: $h_n(b) = \sum_k (-b)^k / (k!\,(2k + 2n + 1))$ for $b < 2$. Otherwise
    $h_0 = \tfrac{\sqrt\pi}{2}\,\mathrm{erf}(\sqrt b)/\sqrt b$ and, integrating by parts,
    $h_{n+1} = ((2n+1) h_n - e^{-b}) / (2b)$.
    """
    b = jnp.asarray(b, _float_dtype(b))
    small = b < _SERIES_BELOW
    bs = jnp.where(small, b, 0.0)
    bc = jnp.where(small, _SERIES_BELOW, b)
    eb = jnp.exp(-bc)
    rb = jnp.sqrt(bc)
    closed = [0.5 * math.sqrt(math.pi) * erf(rb) / rb]
    for n in range(n_max):
        closed.append(((2 * n + 1) * closed[-1] - eb) / (2.0 * bc))
    series = _alternating_series(bs, _series_coeffs(lambda k, n: 2 * k + 2 * n + 1, n_max))
    return [jnp.where(small, series[..., n], closed[n]) for n in range(n_max + 1)]


def _float_dtype(x: Any) -> Any:
    return jnp.result_type(x, float)


def _rejection_loop(key: Array, shape: tuple[int, ...], dtype: Any, propose: Any) -> Array:
    """Run ``propose(key) -> (candidate, accepted)`` until every element has accepted.

    Each element keeps its *first* accepted candidate of an i.i.d. sequence of
    proposals, so the result is an exact draw from the rejection sampler's target.
    """

    def cond(state):
        return ~jnp.all(state[2])

    def body(state):
        key, value, done = state
        key, sub = random.split(key)
        cand, acc = propose(sub)
        value = jnp.where(done, value, cand)
        return key, value, done | acc

    init = (key, jnp.zeros(shape, dtype), jnp.zeros(shape, bool))
    return lax.while_loop(cond, body, init)[1]


# --------------------------------------------------------------------------------------
# Constraint and bijection
# --------------------------------------------------------------------------------------


class _UnitDisk(constraints.ParameterFreeConstraint):
    r"""The open unit disk $\{e : \sum_i e_i^2 < 1\}$ (``event_dim = 1``).

    Modelled on NumPyro's ``_L1Ball``; the canonical instance is
    [`unit_disk`][numpyro_shapes.distributions.unit_disk].
    """

    event_dim = 1

    def __call__(self, e: Any) -> Any:
        xp = np if isinstance(e, (np.ndarray, np.generic)) else jnp
        return xp.sum(e**2, axis=-1) < 1.0

    def feasible_like(self, prototype: Any) -> Any:
        return jnp.zeros_like(prototype)


unit_disk = _UnitDisk()
"""The open unit disk $|e| < 1$: a NumPyro constraint with ``event_dim = 1``.

``biject_to(unit_disk)`` returns
[`RadialTanhTransform`][numpyro_shapes.distributions.RadialTanhTransform]."""


class RadialTanhTransform(ParameterFreeTransform):
    r"""Bijection from $\mathbb{R}^d$ (here $d = 2$) onto the open unit ball.

    $$
    e = \tanh(r)\,\frac{x}{r}, \qquad r = |x|, \qquad
    x = \operatorname{artanh}(|e|)\,\frac{e}{|e|}.
    $$

    The map is radial, so its Jacobian has eigenvalue $\operatorname{sech}^2 r$ along
    $x$ and $\tanh(r)/r$ across it ($d - 1$ times):

    $$
    \log\left|\det \frac{\partial e}{\partial x}\right|
    = \log\operatorname{sech}^2 r + (d - 1)\log\frac{\tanh r}{r}.
    $$

    For $r^2 < 10^{-6}$ the factor $\tanh(r)/r$, its inverse $\operatorname{artanh}(s)/s$
    and the log-determinant use their Taylor series in $r^2$
    ($\tanh r / r = 1 - r^2/3 + 2r^4/15$,
    $\log\operatorname{sech}^2 r = -r^2 + r^4/6$,
    $\log(\tanh r / r) = -r^2/3 + 7r^4/90$), selected with a double ``jnp.where``, so
    values and gradients are finite and exact at $x = 0$. $\log\operatorname{sech}^2 r$ is
    computed as $-2(r + \operatorname{softplus}(-2r) - \log 2)$, accurate for large $r$.

    For $r \gtrsim 19$ (float64) $\tanh r$ rounds to 1 and the image lands on the
    boundary; the inverse clips $|e|$ to $1 - \epsilon$ (as NumPyro's ``L1BallTransform``
    does), and the log-determinant, computed from $x$, stays exact.

    Parameter-free (NumPyro's ``ParameterFreeTransform``): it flattens to an empty pytree,
    so it passes through ``jit``, and all instances compare equal.
    """

    domain = constraints.real_vector
    codomain = unit_disk

    _SMALL_R2 = 1e-6

    def __call__(self, x: Array) -> Array:
        r2 = jnp.sum(x**2, axis=-1, keepdims=True)
        small = r2 < self._SMALL_R2
        r = jnp.sqrt(jnp.where(small, 1.0, r2))
        g = jnp.where(small, 1.0 - r2 / 3.0 + 2.0 * r2**2 / 15.0, jnp.tanh(r) / r)
        return x * g

    def _inverse(self, y: Array) -> Array:
        s2 = jnp.sum(y**2, axis=-1, keepdims=True)
        small = s2 < self._SMALL_R2
        s = jnp.sqrt(jnp.where(small, 0.25, s2))
        eps = jnp.finfo(_float_dtype(y)).eps
        s_clip = jnp.clip(s, None, 1.0 - eps)
        g = jnp.where(small, 1.0 + s2 / 3.0 + s2**2 / 5.0, jnp.arctanh(s_clip) / s)
        return y * g

    def log_abs_det_jacobian(self, x: Array, y: Array, intermediates: Optional[Any] = None) -> Array:
        d = jnp.shape(x)[-1]
        r2 = jnp.sum(x**2, axis=-1)
        small = r2 < self._SMALL_R2
        r = jnp.sqrt(jnp.where(small, 1.0, r2))
        log_sech2 = -2.0 * (r + softplus(-2.0 * r) - math.log(2.0))
        log_g = jnp.log(jnp.tanh(r) / r)
        series = -(1.0 + (d - 1) / 3.0) * r2 + (1.0 / 6.0 + 7.0 * (d - 1) / 90.0) * r2**2
        return jnp.where(small, series, log_sech2 + (d - 1) * log_g)

    def forward_shape(self, shape: tuple[int, ...]) -> tuple[int, ...]:
        if len(shape) < 1:
            raise ShapesShapeError(f"RadialTanhTransform needs a trailing event axis (e.g. shape (2,)), got shape {shape}")
        return shape

    def inverse_shape(self, shape: tuple[int, ...]) -> tuple[int, ...]:
        return self.forward_shape(shape)


@biject_to.register(type(unit_disk))
def _transform_to_unit_disk(constraint: _UnitDisk) -> Transform:
    return RadialTanhTransform()


@jit
def _log_prob_2d(value: Array, sigma_e: Array) -> Array:
    t = 0.5 / sigma_e**2
    m0, m1 = _exp_moments(t, 1)
    u = jnp.sum(value**2, axis=-1)
    inside = u < 1.0
    us = jnp.where(inside, u, 0.0)
    lp = jnp.log1p(-us) - us * t - (math.log(math.pi) + jnp.log(m0 - m1))
    return jnp.where(inside, lp, -jnp.inf)


@jit
def _log_prob_1d(value: Array, sigma_e: Array) -> Array:
    b = 0.5 / sigma_e**2
    h0, h1 = _gauss_moments(b, 1)
    x2 = value**2
    inside = x2 < 1.0
    xs2 = jnp.where(inside, x2, 0.0)
    lp = jnp.log1p(-xs2) - xs2 * b - (math.log(2.0) + jnp.log(h0 - h1))
    return jnp.where(inside, lp, -jnp.inf)


# --------------------------------------------------------------------------------------
# Samplers (jitted with a static shape, so eager calls compile once per shape)
# --------------------------------------------------------------------------------------


def _on_disk(u: Array, sample: Array) -> Array:
    """Point on the disk with squared modulus ``u`` and angle ``2π sample``."""
    theta = 2.0 * math.pi * sample
    rad = jnp.sqrt(u)
    return jnp.stack([rad * jnp.cos(theta), rad * jnp.sin(theta)], axis=-1)


@partial(jit, static_argnames=("shape", "dtype"))
def _sample_uniform_disk(key: Array, shape: tuple[int, ...], dtype: Any) -> Array:
    w = random.uniform(key, (2,) + shape, dtype)
    return _on_disk(w[0], w[1])


@partial(jit, static_argnames=("shape",))
def _sample_ellipticity(key: Array, sigma_e: Array, shape: tuple[int, ...]) -> Array:
    r"""$u \propto (1-u)e^{-tu}$ by truncated-exponential proposals accepted w.p. $1-u$."""
    dtype = sigma_e.dtype
    t = jnp.broadcast_to(0.5 / sigma_e**2, shape)
    em1 = jnp.expm1(-t)

    def propose(k):
        w = random.uniform(k, (2,) + shape, dtype)
        u = -jnp.log1p(w[0] * em1) / t  # exact inverse CDF of e^{-tu} on [0, 1]
        return u, w[1] < 1.0 - u

    k_u, k_theta = random.split(key)
    u = _rejection_loop(k_u, shape, dtype, propose)
    return _on_disk(u, random.uniform(k_theta, shape, dtype))


@partial(jit, static_argnames=("shape",))
def _sample_ellipticity_1d(key: Array, sigma_e: Array, shape: tuple[int, ...]) -> Array:
    r"""$x \propto (1-x^2)e^{-bx^2}$ on $(-1,1)$: Box–Muller normal (σ<1) or uniform proposals."""
    dtype = sigma_e.dtype
    sigma = jnp.broadcast_to(sigma_e, shape)
    b = 0.5 / sigma**2
    use_normal = sigma < 1.0

    def propose(k):
        w = random.uniform(k, (3,) + shape, dtype)
        # Box–Muller normal from (w0, w1), 1 - w0 in (0, 1]; or a uniform on (-1, 1) from w0
        z = jnp.sqrt(-2.0 * jnp.log1p(-w[0])) * jnp.cos(2.0 * math.pi * w[1])
        x = jnp.where(use_normal, sigma * z, 2.0 * w[0] - 1.0)
        inside = jnp.abs(x) < 1.0
        xs = jnp.where(inside, x, 0.0)
        ratio = jnp.where(use_normal, 1.0 - xs**2, (1.0 - xs**2) * jnp.exp(-b * xs**2))
        return xs, inside & (w[2] < ratio)

    return _rejection_loop(key, shape, dtype, propose)


# --------------------------------------------------------------------------------------
# Distributions
# --------------------------------------------------------------------------------------


class UniformDisk(Distribution):
    r"""Uniform distribution on the open unit disk: $p(e_1, e_2) = 1/\pi$ for $|e| < 1$.

    The "flat prior" for maximum-likelihood fits. Over the modulus,
    $p(|e|) = 2|e|$ and $P(|e| \le m) = m^2$. The sampler is exact:
    $|e| = \sqrt{U}$, $\theta = 2\pi V$ with $U, V \sim \mathcal{U}[0, 1)$.

    Args:
        validate_args: NumPyro's argument/sample validation flag.
    """

    arg_constraints: dict[str, Any] = {}
    support = unit_disk

    def __init__(self, *, validate_args: Optional[bool] = None) -> None:
        super().__init__(batch_shape=(), event_shape=(2,), validate_args=validate_args)

    @classmethod
    def infer_shapes(cls, *args: Any, **kwargs: Any) -> tuple[tuple[int, ...], tuple[int, ...]]:
        return (), (2,)

    def sample(self, key: Array, sample_shape: tuple[int, ...] = ()) -> Array:
        return _sample_uniform_disk(key, tuple(sample_shape) + self.batch_shape, jnp.dtype(_float_dtype(0.0)))

    @validate_sample
    def log_prob(self, value: Array) -> Array:
        u = jnp.sum(jnp.asarray(value) ** 2, axis=-1)
        return jnp.where(u < 1.0, -math.log(math.pi), -jnp.inf)

    @property
    def mean(self) -> Array:
        return jnp.zeros(self.batch_shape + (2,))

    @property
    def variance(self) -> Array:
        r"""Per-component variance $\mathrm{E}[e_i^2] = 1/4$."""
        return jnp.full(self.batch_shape + (2,), 0.25)

    @property
    def mean_sq_modulus(self) -> Array:
        r"""$\mathrm{E}|e|^2 = 1/2$."""
        return jnp.full(self.batch_shape, 0.5)

    def cdf_modulus(self, m: Any) -> Array:
        r"""$P(|e| \le m) = m^2$, clipped to $[0, 1]$."""
        m = jnp.clip(jnp.asarray(m, _float_dtype(m)), 0.0, 1.0)
        return m**2


class EllipticityPrior(Distribution):
    r"""The paper's ellipticity prior on the unit disk, normalised exactly.

    Density over the two components $(e_1, e_2)$, with $a = 2\sigma_e^2$:

    $$
    p(e_1, e_2 \mid \sigma_e) = \frac{(1 - |e|^2)\, e^{-|e|^2 / a}}{Z}, \qquad
    Z = \pi \int_0^1 (1 - u)\, e^{-u/a}\, du
      = \pi a \left[1 - a\left(1 - e^{-1/a}\right)\right].
    $$

    (Polar coordinates, $u = |e|^2$, $du = 2|e|\,d|e|$; the $u$ integral is
    $a(1 - e^{-1/a}) - [a^2(1 - e^{-1/a}) - a e^{-1/a}]$.) The closed form cancels
    catastrophically for large $\sigma_e$, so $Z/\pi = m_0(t) - m_1(t)$ with $t = 1/a$ is
    evaluated through the stable moments $m_n(t) = \int_0^1 s^n e^{-ts} ds$
    (series $\sum_k (-t)^k / (k+2)!$ for $t < 2$).

    **Density over the modulus** is $2\pi|e|$ times the above,
    $p(|e|) \propto |e|\,(1 - |e|^2)\, e^{-|e|^2 / 2\sigma_e^2}$ on $[0, 1)$; over
    $u = |e|^2$ the angle is uniform and $p(u) \propto (1 - u)\, e^{-u/a}$ on $[0, 1)$.

    **Sampler (exact).** The angle is $2\pi V$. For $u$, propose from the truncated
    exponential $g(u) \propto e^{-tu}$ on $[0, 1]$ by its exact inverse CDF
    $u = -\operatorname{log1p}\!\big(W \operatorname{expm1}(-t)\big)/t$, and accept with
    probability $1 - u$ (the ratio target/proposal, bounded by 1). The acceptance rate is
    $(m_0 - m_1)/m_0 \ge 1/2$ for every $\sigma_e$; a ``lax.while_loop`` repeats until
    every element has accepted, so each draw is exact up to floating-point rounding of
    ``log1p``/``expm1`` (no truncation, no iteration tolerance).

    Args:
        sigma_e: the prior width $\sigma_e > 0$ (any batch shape). Concrete values are
            checked (finite, $> 0$) on construction and raise
            ``numpyro_shapes.errors.ShapesValueError`` (a ``ValueError``); traced
            values are not checked.
        validate_args: NumPyro's validation flag (also raises ``ValueError`` for
            $\sigma_e \le 0$, and warns on out-of-support ``log_prob`` values).

    Example:
        ```python
        def model():
            e = numpyro.sample("e", EllipticityPrior(0.3))   # e.shape == (2,)
        ```
    """

    arg_constraints = {"sigma_e": constraints.positive}
    support = unit_disk
    pytree_data_fields = ("sigma_e",)

    def __init__(self, sigma_e: Any, *, validate_args: Optional[bool] = None) -> None:
        check_positive("sigma_e", sigma_e)
        self.sigma_e = jnp.asarray(sigma_e, _float_dtype(sigma_e))
        super().__init__(
            batch_shape=jnp.shape(self.sigma_e), event_shape=(2,), validate_args=validate_args
        )

    @classmethod
    def infer_shapes(cls, sigma_e: tuple[int, ...] = ()) -> tuple[tuple[int, ...], tuple[int, ...]]:
        return tuple(sigma_e), (2,)

    # --- pieces ------------------------------------------------------------------------
    @property
    def _t(self) -> Array:
        r"""$t = 1/a = 1 / (2\sigma_e^2)$."""
        return 0.5 / self.sigma_e**2

    @property
    def log_normalizer(self) -> Array:
        r"""$\log Z = \log\pi + \log(m_0(t) - m_1(t))$."""
        m0, m1 = _exp_moments(self._t, 1)
        return math.log(math.pi) + jnp.log(m0 - m1)

    # --- Distribution API --------------------------------------------------------------
    def sample(self, key: Array, sample_shape: tuple[int, ...] = ()) -> Array:
        return _sample_ellipticity(key, self.sigma_e, tuple(sample_shape) + self.batch_shape)

    @validate_sample
    def log_prob(self, value: Array) -> Array:
        r"""$\log p(e) = \operatorname{log1p}(-|e|^2) - |e|^2/(2\sigma_e^2) - \log Z$;
        $-\infty$ for $|e| \ge 1$."""
        return _log_prob_2d(jnp.asarray(value), self.sigma_e)

    @property
    def mean(self) -> Array:
        return jnp.zeros(self.batch_shape + (2,), self.sigma_e.dtype)

    @property
    def mean_sq_modulus(self) -> Array:
        r"""$\mathrm{E}|e|^2 = \dfrac{\int_0^1 u(1-u)e^{-tu}du}{\int_0^1 (1-u)e^{-tu}du}
        = \dfrac{m_1 - m_2}{m_0 - m_1}
        = \dfrac{t - 2 + (t + 2)e^{-t}}{t\,(t - 1 + e^{-t})}$, which tends to $1/3$ as
        $\sigma_e \to \infty$ and to $2\sigma_e^2$ as $\sigma_e \to 0$."""
        m0, m1, m2 = _exp_moments(self._t, 2)
        return (m1 - m2) / (m0 - m1)

    @property
    def variance(self) -> Array:
        r"""Per-component variance $\mathrm{E}[e_1^2] = \mathrm{E}[e_2^2] = \mathrm{E}|e|^2/2$
        (the covariance is isotropic and diagonal); shape ``batch_shape + (2,)``."""
        v = 0.5 * self.mean_sq_modulus
        return jnp.broadcast_to(v[..., None], self.batch_shape + (2,))

    def cdf_modulus(self, m: Any) -> Array:
        r"""CDF of the modulus, $P(|e| \le m)$, in closed form.

        With $v = m^2$ and $s = u/v$,

        $$
        P(|e| \le m) = \frac{\int_0^v (1-u)e^{-tu}du}{\int_0^1 (1-u)e^{-tu}du}
        = \frac{v\,[m_0(tv) - v\, m_1(tv)]}{m_0(t) - m_1(t)},
        $$

        i.e. $[(t-1)(1 - e^{-tv}) + t v e^{-tv}] / (t - 1 + e^{-t})$.

        Args:
            m: moduli, broadcastable against ``batch_shape``; clipped to $[0, 1]$.

        Returns:
            The CDF, shape ``broadcast(m.shape, batch_shape)``.
        """
        m = jnp.clip(jnp.asarray(m, self.sigma_e.dtype), 0.0, 1.0)
        v = m**2
        t = self._t
        m0v, m1v = _exp_moments(t * v, 1)
        m0, m1 = _exp_moments(t, 1)
        return v * (m0v - v * m1v) / (m0 - m1)


class EllipticityPrior1D(Distribution):
    r"""The paper's one-component prior $p(e_1) \propto (1 - e_1^2)\,e^{-e_1^2/2\sigma_e^2}$.

    Support $(-1, 1)$, ``event_shape = ()``. With $b = 1/(2\sigma_e^2)$ and
    $\int_{-1}^{1} x^2 e^{-bx^2}dx = -2\sigma_e^2 e^{-b} + \sigma_e^2 \int_{-1}^{1} e^{-bx^2}dx$
    (by parts, $x \cdot x e^{-bx^2}$),

    $$
    Z = \int_{-1}^{1}(1 - x^2)\, e^{-x^2/2\sigma_e^2}\, dx
      = \sqrt{2\pi}\,\sigma_e\,(1 - \sigma_e^2)\,
        \mathrm{erf}\!\left(\frac{1}{\sqrt 2\,\sigma_e}\right)
        + 2\sigma_e^2\, e^{-1/2\sigma_e^2}.
    $$

    For $\sigma_e > 1$ the two terms cancel (the limit is $4/3$), so
    $Z = 2[h_0(b) - h_1(b)]$ is evaluated through the stable moments
    $h_n(b) = \int_0^1 s^{2n}e^{-bs^2}ds$.

    **Sampler (exact).** Rejection with acceptance rate $\ge 0.48$ for all $\sigma_e$:
    for $\sigma_e < 1$ propose $x = \sigma_e z$ with $z$ a Box–Muller normal
    ($z = \sqrt{-2\log U}\cos 2\pi V$; exact to rounding, unlike an ``erfinv``-based normal
    whose float64 tails are only good to $\sim 10^{-10}$) and accept with probability
    $(1 - x^2)\,\mathbb{1}[|x| < 1]$; for $\sigma_e \ge 1$ propose $x \sim \mathcal{U}(-1, 1)$
    and accept with probability $(1 - x^2)e^{-bx^2}$.

    Args:
        sigma_e: the prior width $\sigma_e > 0$ (any batch shape); concrete values are
            checked as in [`EllipticityPrior`][numpyro_shapes.distributions.EllipticityPrior].
        validate_args: NumPyro's validation flag.
    """

    arg_constraints = {"sigma_e": constraints.positive}
    support = constraints.open_interval(-1.0, 1.0)
    pytree_data_fields = ("sigma_e",)

    def __init__(self, sigma_e: Any, *, validate_args: Optional[bool] = None) -> None:
        check_positive("sigma_e", sigma_e)
        self.sigma_e = jnp.asarray(sigma_e, _float_dtype(sigma_e))
        super().__init__(batch_shape=jnp.shape(self.sigma_e), event_shape=(), validate_args=validate_args)

    @property
    def _b(self) -> Array:
        return 0.5 / self.sigma_e**2

    @property
    def log_normalizer(self) -> Array:
        r"""$\log Z = \log 2 + \log(h_0(b) - h_1(b))$."""
        h0, h1 = _gauss_moments(self._b, 1)
        return math.log(2.0) + jnp.log(h0 - h1)

    def sample(self, key: Array, sample_shape: tuple[int, ...] = ()) -> Array:
        return _sample_ellipticity_1d(key, self.sigma_e, tuple(sample_shape) + self.batch_shape)

    @validate_sample
    def log_prob(self, value: Array) -> Array:
        r"""$\log p = \operatorname{log1p}(-e_1^2) - e_1^2/(2\sigma_e^2) - \log Z$;
        $-\infty$ for $|e_1| \ge 1$."""
        return _log_prob_1d(jnp.asarray(value), self.sigma_e)

    @property
    def mean(self) -> Array:
        return jnp.zeros(self.batch_shape, self.sigma_e.dtype)

    @property
    def variance(self) -> Array:
        r"""$\mathrm{Var}(e_1) = \dfrac{h_1 - h_2}{h_0 - h_1}$, where
        $h_2 = (3h_1 - e^{-b})/(2b)$; in closed form
        $\dfrac{\sigma_e^2 (1 - 3\sigma_e^2)\,\sqrt{2\pi}\sigma_e\,\mathrm{erf}(1/\sqrt2\sigma_e)
        + 6\sigma_e^4 e^{-b}}{Z}$. Tends to $1/5$ as $\sigma_e \to \infty$."""
        h0, h1, h2 = _gauss_moments(self._b, 2)
        return (h1 - h2) / (h0 - h1)

    def cdf(self, value: Any) -> Array:
        r"""$P(e_1 \le x) = \tfrac12 + \operatorname{sign}(x)\, G(|x|)/Z$, with
        $G(y) = \int_0^y (1 - s^2)e^{-bs^2}ds = y\,[h_0(by^2) - y^2 h_1(by^2)]$."""
        x = jnp.clip(jnp.asarray(value, self.sigma_e.dtype), -1.0, 1.0)
        y = jnp.abs(x)
        b = self._b
        h0y, h1y = _gauss_moments(b * y**2, 1)
        h0, h1 = _gauss_moments(b, 1)
        g = y * (h0y - y**2 * h1y)
        return 0.5 + jnp.sign(x) * g / (2.0 * (h0 - h1))
