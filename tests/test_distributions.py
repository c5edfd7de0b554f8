"""Ellipticity priors, the unit-disk constraint and its bijection."""

import warnings
from decimal import Decimal, getcontext

import jax

jax.config.update("jax_enable_x64", True)  # harmless if conftest already did it

import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.distributions.transforms import biject_to
from scipy import stats
from scipy.integrate import quad

import numpyro
from numpyro.diagnostics import effective_sample_size
from numpyro.infer import MCMC, NUTS
from numpyro_shapes.distributions import (
    EllipticityPrior,
    EllipticityPrior1D,
    RadialTanhTransform,
    UniformDisk,
    unit_disk,
)
from numpyro_shapes.errors import ShapesValueError

SIGMAS = [0.05, 0.2, 0.3, 0.5, 1.0, 5.0]
KEY = jax.random.PRNGKey(20161214)
P_MIN = 1e-3  # KS tests: a correct sampler fails at this rate per test


# ---------------------------------------------------------------------------------------
# Quadrature and high-precision references (independent of the module's formulas)
# ---------------------------------------------------------------------------------------


def _composite_gl(a, b, n_panels, order=20):
    """Nodes and weights of composite Gauss-Legendre on [a, b]."""
    x, w = np.polynomial.legendre.leggauss(order)
    edges = np.linspace(a, b, n_panels + 1)
    lo, hi = edges[:-1, None], edges[1:, None]
    nodes = 0.5 * (hi - lo) * x + 0.5 * (hi + lo)
    weights = 0.5 * (hi - lo) * w * np.ones_like(nodes)
    return nodes.ravel(), weights.ravel()


def _polar_integral(log_prob, n_theta=32):
    """Integral of exp(log_prob(e)) over the unit disk: GL in r, periodic trapezoid in θ."""
    r, wr = _composite_gl(0.0, 1.0, 50)
    theta = 2 * np.pi * np.arange(n_theta) / n_theta
    rr, tt = np.meshgrid(r, theta, indexing="ij")
    e = jnp.asarray(np.stack([rr * np.cos(tt), rr * np.sin(tt)], axis=-1))
    f = np.exp(np.asarray(log_prob(e)))
    return float(np.sum(f * (wr * r)[:, None]) * (2 * np.pi / n_theta))


getcontext().prec = 160


def _D(x):
    return Decimal(repr(float(x)))


def _ref_2d(sigma, v=None):
    """Decimal references: Z/π, E|e|^2 and P(|e|^2 <= v) from the textbook closed forms."""
    t = 1 / (2 * _D(sigma) ** 2)
    et = (-t).exp()
    z_over_pi = (t - 1 + et) / t**2
    msq = (t - 2 + (t + 2) * et) / (t * (t - 1 + et))
    out = [z_over_pi, msq]
    if v is not None:
        v = _D(v)
        etv = (-t * v).exp()
        out.append(((t - 1) * (1 - etv) + t * v * etv) / (t - 1 + et))
    return [float(x) for x in out]


def _ref_1d(sigma):
    """Decimal references: Z and Var(e1) via the erf closed forms (erf by its Taylor series)."""
    s = _D(sigma)
    c = 1 / (s * Decimal(2).sqrt())
    if c > 8:  # erfc(8) < 1e-28: erf(c) = 1 to far beyond float64
        sqrt_pi_erf = Decimal("3.14159265358979323846264338327950288419716939937510582097494").sqrt()
    else:  # sqrt(pi) * erf(c) = 2 * sum (-1)^n c^(2n+1) / (n! (2n+1))
        term, acc, n = c, Decimal(0), 0
        while True:
            add = term / (2 * n + 1)
            acc += add
            if abs(add) < Decimal(10) ** -60 and n > 5:
                break
            n += 1
            term = -term * c * c / n
        sqrt_pi_erf = 2 * acc
    big_s = s * Decimal(2).sqrt() * sqrt_pi_erf  # sqrt(2π) σ erf(c)
    eb = (-(c * c)).exp()
    z = (1 - s**2) * big_s + 2 * s**2 * eb
    var = (s**2 * (1 - 3 * s**2) * big_s + 6 * s**4 * eb) / z
    return float(z), float(var)


# ---------------------------------------------------------------------------------------
# Normalisation and closed forms
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("sigma", SIGMAS)
def test_ellipticity_prior_normalised_by_2d_quadrature(sigma):
    assert abs(_polar_integral(EllipticityPrior(sigma).log_prob) - 1.0) < 1e-10


def test_uniform_disk_normalised_by_2d_quadrature():
    assert abs(_polar_integral(UniformDisk().log_prob) - 1.0) < 1e-10


@pytest.mark.parametrize("sigma", SIGMAS)
def test_1d_prior_normalised_by_quadrature(sigma):
    x, w = _composite_gl(-1.0, 1.0, 200)
    total = np.sum(w * np.exp(np.asarray(EllipticityPrior1D(sigma).log_prob(jnp.asarray(x)))))
    assert abs(total - 1.0) < 1e-10


@pytest.mark.parametrize("sigma", np.geomspace(0.01, 1000.0, 29).tolist() + [0.5 - 1e-12, 0.5 + 1e-12])
def test_closed_forms_match_high_precision_reference(sigma):
    """Stable evaluation agrees with the (cancelling) textbook formulas evaluated in 160 digits."""
    z_over_pi, msq, cdf_half = _ref_2d(sigma, v=0.25)
    d = EllipticityPrior(sigma)
    assert abs(float(d.log_normalizer) - (np.log(np.pi) + np.log(z_over_pi))) < 1e-14
    np.testing.assert_allclose(float(d.mean_sq_modulus), msq, rtol=1e-13)
    np.testing.assert_allclose(float(d.cdf_modulus(0.5)), cdf_half, rtol=1e-13)
    z1, var1 = _ref_1d(sigma)
    d1 = EllipticityPrior1D(sigma)
    assert abs(float(d1.log_normalizer) - np.log(z1)) < 1e-14
    np.testing.assert_allclose(float(d1.variance), var1, rtol=1e-13)


def test_limits():
    # σ → ∞: p(u) ∝ (1-u) gives E u = 1/3; the 1-D density ∝ (1-x^2) has variance 1/5.
    np.testing.assert_allclose(float(EllipticityPrior(1e6).mean_sq_modulus), 1 / 3, rtol=1e-10)
    np.testing.assert_allclose(float(EllipticityPrior1D(1e6).variance), 1 / 5, rtol=1e-10)
    # σ → 0: u ~ Exp(rate 1/2σ^2), E u = 2σ^2 (1 - 4σ^2 + ...).
    s = 1e-3
    t = 1 / (2 * s**2)  # e^{-t} underflows: E u = (t - 2) / (t (t - 1)) exactly
    np.testing.assert_allclose(float(EllipticityPrior(s).mean_sq_modulus), (t - 2) / (t * (t - 1)), rtol=1e-14)
    assert not np.isclose(float(EllipticityPrior(s).mean_sq_modulus), 2 * s**2, rtol=1e-7, atol=0)


@pytest.mark.parametrize("sigma", [0.05, 0.3, 1.0, 5.0])
def test_moments_and_cdfs_against_quadrature(sigma):
    d, d1 = EllipticityPrior(sigma), EllipticityPrior1D(sigma)
    r, wr = _composite_gl(0.0, 1.0, 100)
    pr = 2 * np.pi * r * np.exp(np.asarray(d.log_prob(jnp.stack([jnp.asarray(r), jnp.zeros_like(r)], -1))))
    np.testing.assert_allclose(np.sum(wr * pr * r**2), float(d.mean_sq_modulus), rtol=1e-11)
    np.testing.assert_allclose(np.asarray(d.variance), np.sum(wr * pr * r**2) / 2 * np.ones(2), rtol=1e-11)
    for m in (0.1, 0.37, 0.8, 0.999):
        rm, wm = _composite_gl(0.0, m, 50)
        pm = 2 * np.pi * rm * np.exp(np.asarray(d.log_prob(jnp.stack([jnp.asarray(rm), 0 * rm], -1))))
        assert abs(float(d.cdf_modulus(m)) - np.sum(wm * pm)) < 1e-12
    x, w = _composite_gl(-1.0, 1.0, 200)
    px = np.exp(np.asarray(d1.log_prob(jnp.asarray(x))))
    np.testing.assert_allclose(np.sum(w * px * x**2), float(d1.variance), rtol=1e-11)
    for q in (-0.9, -0.2, 0.0, 0.15, 0.7):
        xq, wq = _composite_gl(-1.0, q, 100)
        assert abs(float(d1.cdf(q)) - np.sum(wq * np.exp(np.asarray(d1.log_prob(jnp.asarray(xq)))))) < 1e-12
    assert float(d.cdf_modulus(0.0)) == 0.0 and float(d.cdf_modulus(1.0)) == pytest.approx(1.0, abs=1e-15)
    np.testing.assert_allclose(np.asarray(d.mean), 0.0)
    np.testing.assert_allclose(float(d1.mean), 0.0)


@jax.jit
def _sigma_objective(s):
    e = jnp.array([0.2, -0.1])
    return EllipticityPrior(s).log_prob(e) + EllipticityPrior(s).mean_sq_modulus + EllipticityPrior1D(s).log_prob(0.3)


_sigma_objective_grad = jax.jit(jax.grad(_sigma_objective))


@pytest.mark.parametrize("sigma", [0.3, 0.5, 1.0, 5.0])
def test_gradients_in_sigma_match_finite_differences(sigma):
    f = _sigma_objective
    h = 1e-5 * sigma
    fd = (f(sigma + h) - f(sigma - h)) / (2 * h)
    g = _sigma_objective_grad(sigma)
    assert np.isfinite(float(g))
    np.testing.assert_allclose(float(g), float(fd), rtol=1e-7)


# ---------------------------------------------------------------------------------------
# Samplers
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("sigma", [0.05, 0.3, 1.0, 5.0])
def test_sampler_matches_radial_cdf_and_uniform_angle(sigma):
    d = EllipticityPrior(sigma)
    n = 20_000
    e = np.asarray(d.sample(jax.random.fold_in(KEY, int(1000 * sigma)), (n,)))
    assert e.shape == (n, 2) and np.all(np.sum(e**2, -1) < 1)
    mod = np.hypot(e[:, 0], e[:, 1])
    cdf = lambda m: np.asarray(d.cdf_modulus(jnp.asarray(m)))  # noqa: E731
    assert stats.kstest(mod, cdf).pvalue > P_MIN
    # the test has power: half the width (or, where σ_e >= 1 barely matters, the flat disk)
    # is rejected decisively
    alt = EllipticityPrior(sigma / 2) if sigma < 1 else UniformDisk()
    assert stats.kstest(mod, lambda m: np.asarray(alt.cdf_modulus(jnp.asarray(m)))).pvalue < 1e-6
    angle = (np.arctan2(e[:, 1], e[:, 0]) + np.pi) / (2 * np.pi)
    assert stats.kstest(angle, "uniform").pvalue > P_MIN
    u = mod**2
    se = u.std(ddof=1) / np.sqrt(n)
    assert abs(u.mean() - float(d.mean_sq_modulus)) < 4 * se
    for i in range(2):
        se_i = (e[:, i] ** 2).std(ddof=1) / np.sqrt(n)
        assert abs(np.mean(e[:, i] ** 2) - float(d.variance[i])) < 4 * se_i


def test_uniform_disk_sampler():
    d = UniformDisk()
    e = np.asarray(d.sample(KEY, (20_000,)))
    mod = np.hypot(e[:, 0], e[:, 1])
    assert np.all(mod < 1)
    assert stats.kstest(mod, lambda m: np.asarray(d.cdf_modulus(jnp.asarray(m)))).pvalue > P_MIN
    assert stats.kstest(mod, lambda m: np.asarray(EllipticityPrior(1.0).cdf_modulus(jnp.asarray(m)))).pvalue < 1e-6
    angle = (np.arctan2(e[:, 1], e[:, 0]) + np.pi) / (2 * np.pi)
    assert stats.kstest(angle, "uniform").pvalue > P_MIN
    np.testing.assert_allclose(float(d.mean_sq_modulus), 0.5)
    np.testing.assert_allclose(np.asarray(d.variance), [0.25, 0.25])


@pytest.mark.parametrize("sigma", [0.05, 0.3, 0.9, 1.0, 5.0])
def test_1d_sampler_against_quadrature_cdf(sigma):
    d1 = EllipticityPrior1D(sigma)
    grid = np.linspace(-1.0, 1.0, 4001)
    # exact cumulative integral of the density on the grid, panel by panel (GL order 20)
    xg, wg = np.polynomial.legendre.leggauss(20)
    lo, hi = grid[:-1, None], grid[1:, None]
    nodes = 0.5 * (hi - lo) * xg + 0.5 * (hi + lo)
    dens = np.exp(np.asarray(d1.log_prob(jnp.asarray(nodes))))
    cum = np.concatenate([[0.0], np.cumsum(np.sum(0.5 * (hi - lo) * wg * dens, axis=1))])
    cdf = lambda x: np.interp(x, grid, cum)  # noqa: E731
    n = 20_000
    x = np.asarray(d1.sample(jax.random.fold_in(KEY, int(100 * sigma)), (n,)))
    assert x.shape == (n,) and np.all(np.abs(x) < 1)
    assert stats.kstest(x, cdf).pvalue > P_MIN
    assert stats.kstest(x, lambda q: np.asarray(d1.cdf(jnp.asarray(q)))).pvalue > P_MIN
    if sigma < 1:  # power: half the width is rejected; for wide priors, the flat (-1, 1)
        wrong = lambda q: np.asarray(EllipticityPrior1D(sigma / 2).cdf(jnp.asarray(q)))  # noqa: E731
    else:
        wrong = lambda q: (np.clip(q, -1, 1) + 1) / 2  # noqa: E731
    assert stats.kstest(x, wrong).pvalue < 1e-6
    se = (x**2).std(ddof=1) / np.sqrt(n)
    assert abs(np.mean(x**2) - float(d1.variance)) < 4 * se


# ---------------------------------------------------------------------------------------
# Bijection
# ---------------------------------------------------------------------------------------

T = RadialTanhTransform()


def _points(scales, n=4, d=2, seed=0):
    rng = np.random.default_rng(seed)
    out = [np.zeros(d)]
    for s in scales:
        v = rng.normal(size=(n, d))
        out.extend(s * v / np.linalg.norm(v, axis=1, keepdims=True))
    return jnp.asarray(np.array(out))


def test_biject_to_unit_disk_and_constraint():
    t = biject_to(unit_disk)
    assert isinstance(t, RadialTanhTransform) and t == T
    assert isinstance(biject_to(EllipticityPrior(0.3).support), RadialTanhTransform)
    assert T.codomain is unit_disk and unit_disk.event_dim == 1
    np.testing.assert_array_equal(np.asarray(unit_disk(jnp.array([[0.6, 0.79], [0.6, 0.8], [0.0, 1.01]]))), [True, False, False])
    np.testing.assert_array_equal(unit_disk.feasible_like(jnp.ones((3, 2))), np.zeros((3, 2)))
    assert bool(unit_disk(unit_disk.feasible_like(jnp.ones(2))))


def test_round_trip():
    x = _points([1e-9, 1e-4, 1e-3, 0.1, 1.0, 2.0, 4.0])
    e = T(x)
    assert np.all(np.asarray(unit_disk(e)))
    np.testing.assert_allclose(np.asarray(T.inv(e)), np.asarray(x), rtol=1e-12, atol=1e-15)
    ee = _points([1e-9, 1e-3, 0.5, 0.99])
    np.testing.assert_allclose(np.asarray(T(T.inv(ee))), np.asarray(ee), rtol=1e-12, atol=1e-15)
    # the numerical boundary (|e| rounds to 1) maps to a finite point
    assert np.all(np.isfinite(np.asarray(T.inv(jnp.array([1.0, 0.0])))))


@pytest.mark.parametrize("d", [2, 3])
def test_log_abs_det_jacobian_matches_autodiff(d):
    x = _points([1e-8, 1e-4, 9.99e-4, 1.001e-3, 0.3, 1.0, 3.0, 5.0], d=d)
    ladj = np.asarray(T.log_abs_det_jacobian(x, T(x)))
    assert ladj.shape == (x.shape[0],)
    ref = np.linalg.slogdet(np.asarray(jax.jit(jax.vmap(jax.jacfwd(T)))(x)))[1]
    np.testing.assert_allclose(ladj, ref, rtol=0, atol=1e-10)
    # far beyond where tanh saturates, against log sech^2 r + (d-1) log(tanh r / r)
    r = 40.0
    xb = jnp.zeros(d).at[0].set(r)
    exact = np.log(4.0) - 2 * r - 2 * np.log1p(np.exp(-2 * r)) + (d - 1) * (np.log(np.tanh(r)) - np.log(r))
    np.testing.assert_allclose(float(T.log_abs_det_jacobian(xb, T(xb))), exact, rtol=1e-14)


def test_gradients_finite_at_origin():
    def ladj(x):
        return T.log_abs_det_jacobian(x, T(x))

    def potential(x):
        return -(EllipticityPrior(0.3).log_prob(T(x)) + ladj(x))

    @jax.jit
    def derivatives(z):
        return jax.jacfwd(T)(z), jax.jacrev(T.inv)(z), jax.grad(ladj)(z), jax.hessian(ladj)(z), jax.grad(potential)(z)

    jac, jac_inv, g, hess, gp = map(np.asarray, derivatives(jnp.zeros(2)))
    np.testing.assert_allclose(jac, np.eye(2), atol=1e-15)
    np.testing.assert_allclose(jac_inv, np.eye(2), atol=1e-15)
    np.testing.assert_allclose(g, 0.0, atol=1e-15)
    np.testing.assert_allclose(hess, -8 / 3 * np.eye(2), rtol=1e-12)  # series -4/3 r^2
    assert np.all(np.isfinite(gp))


def test_transform_under_jit_as_pytree():
    x = _points([0.5, 2.0])
    out = jax.jit(lambda t, x: t(x))(T, x)
    np.testing.assert_allclose(np.asarray(out), np.asarray(T(x)), rtol=1e-15)
    leaves, treedef = jax.tree_util.tree_flatten(T)
    assert leaves == [] and isinstance(jax.tree_util.tree_unflatten(treedef, leaves), RadialTanhTransform)


# ---------------------------------------------------------------------------------------
# Shapes, jit, vmap
# ---------------------------------------------------------------------------------------


def test_batch_shapes_and_broadcasting():
    sig = jnp.array([0.1, 0.3, 2.0])
    d = EllipticityPrior(sig)
    assert d.batch_shape == (3,) and d.event_shape == (2,)
    assert EllipticityPrior.infer_shapes(sigma_e=(3,)) == ((3,), (2,))
    s = d.sample(KEY, (5,))
    assert s.shape == (5, 3, 2)
    assert d.log_prob(s).shape == (5, 3)
    assert d.log_prob(jnp.array([0.1, 0.2])).shape == (3,)
    lp = d.log_prob(jnp.zeros((4, 1, 2)))
    assert lp.shape == (4, 3)
    np.testing.assert_allclose(np.asarray(lp[0]), [float(EllipticityPrior(float(v)).log_prob(jnp.zeros(2))) for v in sig])
    assert d.mean.shape == (3, 2) and d.variance.shape == (3, 2) and d.mean_sq_modulus.shape == (3,)
    assert d.cdf_modulus(jnp.full((7, 1), 0.5)).shape == (7, 3)
    d1 = EllipticityPrior1D(sig)
    assert d1.batch_shape == (3,) and d1.event_shape == ()
    assert d1.sample(KEY, (5,)).shape == (5, 3) and d1.log_prob(jnp.zeros((5, 3))).shape == (5, 3)
    assert d1.variance.shape == (3,)
    du = UniformDisk()
    assert du.sample(KEY, (5,)).shape == (5, 2) and du.log_prob(jnp.zeros((5, 2))).shape == (5,)
    assert du.expand((3,)).sample(KEY, (4,)).shape == (4, 3, 2)
    # a batch of widths samples each width: the per-width E|e|^2 follows its own sigma
    many = np.asarray(d.sample(KEY, (4000,)))
    u = np.sum(many**2, -1)
    se = u.std(0, ddof=1) / np.sqrt(u.shape[0])
    assert np.all(np.abs(u.mean(0) - np.asarray(d.mean_sq_modulus)) < 4 * se)


def test_jit_and_vmap():
    e = jnp.array([[0.1, 0.2], [0.5, -0.3]])
    lp = jax.jit(lambda s, e: EllipticityPrior(s).log_prob(e))(0.3, e)
    np.testing.assert_allclose(np.asarray(lp), np.asarray(EllipticityPrior(0.3).log_prob(e)), rtol=1e-14)
    sig = jnp.array([0.2, 0.3, 0.4])
    v = jax.vmap(lambda s: EllipticityPrior(s).log_prob(e[0]))(sig)
    np.testing.assert_allclose(np.asarray(v), np.asarray(EllipticityPrior(sig).log_prob(e[0])), rtol=1e-14)
    keys = jax.random.split(KEY, 6)
    samp = jax.jit(jax.vmap(lambda k: EllipticityPrior(0.3).sample(k, (10,))))(keys)
    assert samp.shape == (6, 10, 2) and np.all(np.sum(np.asarray(samp) ** 2, -1) < 1)
    samp_s = jax.vmap(lambda s, k: EllipticityPrior(s).sample(k))(sig, keys[:3])
    assert samp_s.shape == (3, 2)
    # vmap is semantics-preserving: element i is the unbatched draw with key i
    one_by_one = [np.asarray(EllipticityPrior(sig[i]).sample(keys[i])) for i in range(3)]
    np.testing.assert_allclose(np.asarray(samp_s), np.array(one_by_one), rtol=1e-13)
    assert len({tuple(np.round(r, 12)) for r in np.asarray(samp)[:, 0]}) == 6  # keys give distinct draws
    s1 = jax.jit(jax.vmap(lambda k: EllipticityPrior1D(0.3).sample(k, (10,))))(keys)
    assert s1.shape == (6, 10) and np.all(np.abs(np.asarray(s1)) < 1)
    # distributions are pytrees: pass one through jit
    d = EllipticityPrior(sig)
    np.testing.assert_allclose(np.asarray(jax.jit(lambda d, e: d.log_prob(e))(d, e[0])), np.asarray(d.log_prob(e[0])))


# ---------------------------------------------------------------------------------------
# Validation and out-of-support policy
# ---------------------------------------------------------------------------------------


def test_out_of_support_policy():
    outside = jnp.array([[0.9, 0.9], [1.0, 0.0], [0.0, 0.0]])
    for d in (EllipticityPrior(0.3, validate_args=False), UniformDisk(validate_args=False)):
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no warning without validation
            lp = np.asarray(d.log_prob(outside))
        assert lp[0] == -np.inf and lp[1] == -np.inf and np.isfinite(lp[2])
    for d in (EllipticityPrior(0.3, validate_args=True), UniformDisk(validate_args=True)):
        with pytest.warns(UserWarning, match="Out-of-support"):
            lp = np.asarray(d.log_prob(outside))
        assert lp[0] == -np.inf and lp[1] == -np.inf and np.isfinite(lp[2])
    d1 = EllipticityPrior1D(0.3, validate_args=False)
    lp1 = np.asarray(d1.log_prob(jnp.array([-1.5, 1.0, 0.0])))
    assert lp1[0] == -np.inf and lp1[1] == -np.inf and np.isfinite(lp1[2])
    with pytest.warns(UserWarning, match="Out-of-support"):
        EllipticityPrior1D(0.3, validate_args=True).log_prob(jnp.array(1.5))
    # gradients stay finite inside even when the batch holds out-of-support points
    def masked(e):
        lp = EllipticityPrior(0.3, validate_args=False).log_prob(e)
        return jnp.sum(jnp.where(jnp.isfinite(lp), lp, 0.0))

    assert np.all(np.isfinite(np.asarray(jax.grad(masked)(outside))))


@pytest.mark.parametrize("bad", [0.0, -0.3, np.nan, [0.3, -1.0]])
def test_invalid_sigma_raises(bad):
    for cls in (EllipticityPrior, EllipticityPrior1D):
        with pytest.raises(ShapesValueError, match="sigma_e"):
            cls(bad)
        with pytest.raises(ValueError):
            cls(bad, validate_args=True)


def test_valid_sigma_passes_validation():
    EllipticityPrior(jnp.array([0.1, 2.0]), validate_args=True)
    EllipticityPrior1D(0.3, validate_args=True)


# ---------------------------------------------------------------------------------------
# NUTS
# ---------------------------------------------------------------------------------------


def test_nuts_samples_the_prior():
    sigma = 0.3

    def model():
        numpyro.sample("e", EllipticityPrior(sigma))

    mcmc = MCMC(NUTS(model), num_warmup=300, num_samples=2000, progress_bar=False)
    mcmc.run(jax.random.fold_in(KEY, 7))
    e = np.asarray(mcmc.get_samples()["e"])
    assert e.shape == (2000, 2) and np.all(np.sum(e**2, -1) < 1)
    u = np.sum(e**2, -1)
    ess = float(effective_sample_size(u[None, :]))
    assert ess > 200
    err = u.std(ddof=1) / np.sqrt(ess)
    target = float(EllipticityPrior(sigma).mean_sq_modulus)
    assert abs(u.mean() - target) < 5 * err
    # the test resolves the failure it guards against: without the log-Jacobian of
    # RadialTanhTransform NUTS would sample p(e) / |J|, i.e. ∝ e^{-u/2σ^2} artanh|e| / |e|
    a = 2 * sigma**2
    q = lambda r, k: np.exp(-r * r / a) * np.arctanh(r) * r**k  # noqa: E731
    no_jacobian = quad(q, 0, 1, args=(2,))[0] / quad(q, 0, 1, args=(0,))[0]
    assert abs(no_jacobian - target) > 5 * err
