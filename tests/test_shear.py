"""Lensing, shear estimators, measured and predicted m and c.

Exact checks (GalSim, autodiff, closed forms) at tight tolerances; statistical checks in units
of their own standard error, with fixed keys. Long runs are ``slow``.
"""

import galsim
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import numpyro_shapes as ns
from numpyro_shapes import shear, sims
from numpyro_shapes.bias import Corrected
from numpyro_shapes.errors import ShapesShapeError, ShapesValueError
from numpyro_shapes.shear import lens, unlens
from test_examples import _load  # the examples' loader (tests/ is on sys.path under pytest)


def _cases(n=60, seed=1, e_max=0.95):
    rng = np.random.default_rng(seed)
    e_mod = rng.uniform(0, e_max, n)
    phi = rng.uniform(0, 2 * np.pi, n)
    g_mod = rng.uniform(0, 0.3, n)
    psi = rng.uniform(0, 2 * np.pi, n)
    e_s = np.stack([e_mod * np.cos(phi), e_mod * np.sin(phi)], -1)
    g = np.stack([g_mod * np.cos(psi), g_mod * np.sin(psi)], -1)
    return e_s, g


def _galsim_lens(e_s, g):
    # Shear(g) + Shear(e_s): the source's distortion, then the lensing shear applied to it.
    s = galsim.Shear(g1=g[0], g2=g[1]) + galsim.Shear(e1=e_s[0], e2=e_s[1])
    return np.array([s.e1, s.e2])


# --------------------------------------------------------------------------------------
# Lensing map, inverse, Jacobian
# --------------------------------------------------------------------------------------


def test_lens_matches_galsim_shear_composition():
    e_s, g = _cases()
    ours = np.asarray(lens(e_s, g))
    for k in range(len(e_s)):
        np.testing.assert_allclose(ours[k], _galsim_lens(e_s[k], g[k]), rtol=0, atol=1e-12)


def _distortion_of(q):
    return np.array([q[0, 0] - q[1, 1], 2 * q[0, 1]]) / (q[0, 0] + q[1, 1])


def test_lens_matches_second_moment_transformation():
    """Q_image = A Q_source A^T with A = [[1+g1, g2],[g2, 1-g1]] (the inverse lensing Jacobian)."""
    e_s, g = _cases(seed=2)
    ours = np.asarray(lens(e_s, g))
    for k in range(len(e_s)):
        a, b = e_s[k]
        q_s = 0.5 * np.array([[1 + a, b], [b, 1 - a]])
        g1, g2 = g[k]
        A = np.array([[1 + g1, g2], [g2, 1 - g1]])
        np.testing.assert_allclose(ours[k], _distortion_of(A @ q_s @ A.T), atol=1e-13)


def test_unlens_is_the_exact_inverse_and_zero_shear_is_identity():
    e_s, g = _cases(seed=3)
    np.testing.assert_allclose(unlens(lens(e_s, g), g), e_s, atol=1e-13)
    np.testing.assert_allclose(lens(unlens(e_s, g), g), e_s, atol=1e-13)
    np.testing.assert_allclose(lens(e_s, np.zeros(2)), e_s, atol=0)
    # GalSim: the inverse is the composition with -g on the left.
    for k in range(10):
        s = galsim.Shear(g1=-g[k, 0], g2=-g[k, 1]) + galsim.Shear(e1=e_s[k, 0], e2=e_s[k, 1])
        np.testing.assert_allclose(unlens(e_s[k], g[k]), [s.e1, s.e2], atol=1e-12)


def test_weak_shear_limit_matches_paper_first_order_form():
    """Aligned, real case: e ≈ e_s + 2g(1 - e_s^2) with error O(g^2)."""
    es = jnp.linspace(-0.9, 0.9, 19)
    for gval in (1e-3, 1e-4):
        e = lens(jnp.stack([es, 0 * es], -1), jnp.array([gval, 0.0]))
        err = jnp.max(jnp.abs(e[:, 0] - (es + 2 * gval * (1 - es**2))))
        assert err < 10 * gval**2
        assert err > 0.01 * gval**2  # the second-order term really is there
    np.testing.assert_allclose(e[:, 1], 0.0, atol=0)


def test_lens_jit_vmap_grad():
    e_s, g = _cases(n=8, seed=4)
    f = jax.jit(jax.vmap(lens))
    np.testing.assert_allclose(f(e_s, g), lens(e_s, g), rtol=1e-14)
    # d e1 / d g1 at e_s = 0, g = 0 is 2 (the responsivity of a round source).
    d = jax.jacfwd(lens, argnums=1)(jnp.zeros(2), jnp.zeros(2))
    np.testing.assert_allclose(d, 2 * np.eye(2), atol=1e-15)


def test_jacobian_determinant_matches_autodiff_and_galsim():
    """|de/de_s| = ((1-|g|^2)/D)^3, against det(jacfwd) and GalSim finite differences."""
    e_s, g = _cases(n=40, seed=5, e_max=0.9)
    closed = np.asarray(shear.lens_jacobian_det(e_s, g))
    auto = np.linalg.det(np.asarray(jax.vmap(jax.jacfwd(lens))(jnp.asarray(e_s), jnp.asarray(g))))
    np.testing.assert_allclose(closed, auto, rtol=1e-12)
    h = 1e-5
    for k in range(8):
        jac = np.stack([(_galsim_lens(e_s[k] + h * d, g[k]) - _galsim_lens(e_s[k] - h * d, g[k])) / (2 * h) for d in np.eye(2)], -1)
        np.testing.assert_allclose(np.linalg.det(jac), closed[k], rtol=1e-8)
    # the inverse map's determinant is the reciprocal (D D' = (1 - |g|^2)^2)
    e = np.asarray(lens(e_s, g))
    np.testing.assert_allclose(shear.lens_jacobian_det(e, -g) * closed, 1.0, rtol=1e-12)
    # differentiable and vmappable
    dg = jax.grad(lambda gg: shear.lens_jacobian_det(jnp.array([0.3, 0.1]), gg))(jnp.zeros(2))
    np.testing.assert_allclose(dg, -6 * np.array([0.3, 0.1]), atol=1e-14)  # d/dg (1 - 2 Re(g e*))^3


def test_lensed_prior_density_is_normalised():
    """p(e|g) = p_s(unlens(e, g)) |de_s/de| integrates to 1 over the disk (polar quadrature)."""
    prior = ns.EllipticityPrior(0.3)
    u, wu = np.polynomial.legendre.leggauss(200)
    rad = 0.5 * (u + 1)  # |e| in (0, 1)
    phi = 2 * np.pi * np.arange(256) / 256
    e = np.stack([np.outer(rad, np.cos(phi)), np.outer(rad, np.sin(phi))], -1)
    for g in ([0.0, 0.0], [0.1, -0.05], [0.3, 0.2]):
        dens = np.exp(np.asarray(shear.lensed_log_prob(prior, jnp.asarray(e), jnp.asarray(g))))
        total = np.sum(0.5 * wu[:, None] * rad[:, None] * dens) * (2 * np.pi / 256)
        np.testing.assert_allclose(total, 1.0, atol=1e-6)


def test_lensing_rejects_bad_input_by_name():
    with pytest.raises(ShapesValueError, match=r"g must lie inside the unit disk, \|e\| < 1"):
        lens(jnp.zeros(2), jnp.array([1.0, 0.0]))
    with pytest.raises(ShapesValueError, match="e_s must lie inside"):
        lens(jnp.array([0.8, 0.7]), jnp.zeros(2))
    with pytest.raises(ShapesValueError, match="g must be finite"):
        lens(jnp.zeros(2), jnp.array([jnp.nan, 0.0]))
    with pytest.raises(ShapesShapeError, match="do not broadcast"):
        lens(jnp.zeros((3, 2)), jnp.zeros((4, 2)))
    with pytest.raises(ShapesShapeError, match="trailing axis of length 2"):
        shear.lens_jacobian_det(jnp.zeros(3), jnp.zeros(2))
    with pytest.raises(ShapesValueError, match="g must satisfy"):
        shear.ring_mean_e1(0.3, 1.5)
    with pytest.raises(ShapesValueError, match="e_mod must lie in"):
        shear.responsivity_ring(1.0)


# --------------------------------------------------------------------------------------
# Responsivities: exact noise-free lensing of rings and populations
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("eps", [0.3, 0.6])
def test_ring_estimator_is_unbiased_to_order_g3(eps):
    """A lensed ring gives ĝ = g[1 - g²(1-ε²)(2-3ε²)/(2-ε²) + O(g⁴)] with R = 2(1 - ε²/2)."""
    ring = sims.ring(32, eps, angle0=0.1)
    R = shear.responsivity_ring(eps)
    coef = -(1 - eps**2) * (2 - 3 * eps**2) / (2 - eps**2)
    for g in (0.003, 0.01, 0.03):
        e = lens(ring, jnp.array([g, 0.0]))
        np.testing.assert_allclose(jnp.mean(e, 0), [shear.ring_mean_e1(eps, g), 0.0], atol=1e-15)
        est = shear.estimate(e, R)
        rel = float(est.g[0]) / g - 1
        assert abs(rel / g**2 - coef) < 1.5 * g**2  # the O(g^4) remainder
        assert abs(float(est.g[1])) < 1e-15
    # a ring lensed along g2 responds with the same R (rotation covariance)
    e = lens(ring, jnp.array([0.0, 0.01]))
    np.testing.assert_allclose(shear.estimate(e, R).g, [0.0, shear.ring_mean_e1(eps, 0.01) / R], atol=1e-15)


def test_1d_responsivity_uses_the_variance_not_sigma_e():
    """1-D population: ĝ = ⟨e⟩/(2(1 - Var e1)) = g[1 + g²(4(⟨x²⟩-⟨x⁴⟩)/(1-⟨x²⟩) - 1) + ...]."""
    sigma_e = 0.3
    nodes, w = shear.prior_quadrature_1d(sigma_e, 96)
    x2 = float(jnp.sum(w * nodes[:, 0] ** 2))
    x4 = float(jnp.sum(w * nodes[:, 0] ** 4))
    var = float(ns.EllipticityPrior1D(sigma_e).variance)
    np.testing.assert_allclose(x2, var, rtol=1e-12)  # the quadrature reproduces the distribution
    R = shear.responsivity_1d(sigma_e)
    np.testing.assert_allclose(R, 2 * (1 - var), rtol=1e-15)
    coef = 4 * (x2 - x4) / (1 - x2) - 1
    for g in (0.003, 0.01, 0.03):
        e = lens(nodes, jnp.array([g, 0.0]))  # exact lensing of every node
        mean = float(jnp.sum(w * e[:, 0]))
        np.testing.assert_allclose(mean, shear.mean_e1_1d(sigma_e, g), rtol=1e-13)
        rel = mean / (R * g) - 1
        assert abs(rel / g**2 - coef) < 2 * g**2
        np.testing.assert_allclose(e[:, 1], 0.0, atol=0)
    # The printed 2(1 - σ_e²) with the prior's *parameter* would give m ≈ +0.02:
    m_printed = (1 - var) / (1 - sigma_e**2) - 1
    assert 0.015 < m_printed < 0.025


def test_general_responsivity_for_the_2d_prior_population():
    """R = 2(1 - ⟨|e|²⟩/2) for a population drawn from EllipticityPrior (exact ring formula averaged over |e|)."""
    sigma_e = 0.3
    t = 0.5 / sigma_e**2
    u, wu = np.polynomial.legendre.leggauss(80)
    u = 0.5 * (u + 1)
    pu = wu * (1 - u) * np.exp(-t * u)
    pu /= pu.sum()
    R = shear.responsivity_prior(sigma_e)
    np.testing.assert_allclose(R, shear.responsivity(np.sum(pu * u)), rtol=1e-12)
    for g in (0.01, 0.03):
        mean = np.sum(pu * np.asarray(shear.ring_mean_e1(np.sqrt(u), g)))
        assert abs(mean / (R * g) - 1) < g**2  # O(g^2), coefficient < 1


def test_quantile_population_is_the_prior():
    x = shear.quantile_population_1d(0.3, 400)
    np.testing.assert_allclose(x[:, 0], -x[::-1, 0], atol=0)
    np.testing.assert_allclose(ns.EllipticityPrior1D(0.3).cdf(x[:, 0]), (np.arange(400) + 0.5) / 400, atol=1e-12)


# --------------------------------------------------------------------------------------
# Estimators
# --------------------------------------------------------------------------------------


def test_estimate_excludes_and_counts_failed_fits(key):
    e = np.asarray(jax.random.normal(key, (40, 2))) * 0.2
    valid = np.ones(40, bool)
    valid[[3, 17, 29]] = False
    e_bad = e.copy()
    e_bad[[3, 17]] = np.nan
    est = shear.estimate(e_bad, 1.9, valid=valid)
    ref = shear.estimate(e[valid], 1.9)
    np.testing.assert_allclose(est.g, ref.g, rtol=1e-14)
    np.testing.assert_allclose(est.stderr, ref.stderr, rtol=1e-14)
    assert int(est.n_used) == 37 and int(est.n_failed) == 3
    np.testing.assert_allclose(est.g, e[valid].mean(0) / 1.9, rtol=1e-13)
    with pytest.raises(ShapesValueError, match="non-finite rows"):
        shear.estimate(e_bad, 1.9)  # NaN without a mask
    with pytest.raises(ShapesValueError, match="non-finite rows"):
        shear.estimate(e_bad, 1.9, valid=np.ones(40, bool))
    with pytest.raises(ShapesShapeError, match="valid must have shape"):
        shear.estimate(e, 1.9, valid=valid[:-1])
    with pytest.raises(ShapesValueError, match="responsivity must be finite and > 0"):
        shear.estimate(e, 0.0)
    with pytest.raises(ShapesValueError, match="group_size"):
        shear.estimate(e, 1.9, group_size=3)
    with pytest.raises(ShapesShapeError, match="bias must be"):
        shear.estimate(e, 1.9, bias=np.zeros(3))
    # jit-able with the mask as data
    jitted = jax.jit(lambda a, v: shear.estimate(a, 1.9, valid=v).g)
    np.testing.assert_allclose(jitted(jnp.asarray(e_bad), jnp.asarray(valid)), est.g, rtol=1e-14)


def test_per_galaxy_and_global_corrections():
    rng = np.random.default_rng(0)
    e = rng.normal(0, 0.2, (30, 2))
    b = rng.normal(0, 0.01, (30, 2))
    pg = shear.estimate(e, 1.9, bias=b)
    gl = shear.estimate(e, 1.9, bias=b.mean(0))
    np.testing.assert_allclose(pg.g, gl.g, rtol=1e-13)  # same mean, different errors
    np.testing.assert_allclose(pg.g, (e - b).mean(0) / 1.9, rtol=1e-13)
    # Corrected -> (n, 2): 1-D fits (names ("e1",)) and 2-D fits, invalid rows NaN
    est = jnp.asarray(rng.normal(0, 0.2, (4, 1)))
    cor = Corrected(est, est, est * 0, est * 0, jnp.array([True, True, False, True]), ("e1",))
    out = shear.corrected_ellipticity(cor)
    np.testing.assert_allclose(out[[0, 1, 3], 0], est[[0, 1, 3], 0])
    np.testing.assert_allclose(out[[0, 1, 3], 1], 0.0)
    assert np.all(np.isnan(out[2]))
    cor2 = Corrected(jnp.ones((2, 3)), jnp.ones((2, 3)), 0, 0, jnp.array([True, True]), ("e[0]", "e[1]", "size"))
    np.testing.assert_allclose(shear.corrected_ellipticity(cor2), 1.0)


def test_standard_errors_match_monte_carlo_with_and_without_groups(key):
    """Grouped (rotated-pair) errors are right and much smaller than shape noise."""
    n_rep, n_pairs = 2000, 50

    def one(k):
        k1, k2 = jax.random.split(k)
        e0 = 0.3 * jax.random.normal(k1, (n_pairs, 2))
        noise = 0.02 * jax.random.normal(k2, (n_pairs, 2, 2))
        e = (jnp.stack([e0, -e0], 1) + noise).reshape(-1, 2) + 0.01  # shape noise cancels in pairs
        a = shear.estimate(e, 2.0, group_size=2)
        b = shear.estimate(e, 2.0)
        return a.g, a.stderr, b.stderr

    g, err_pairs, err_naive = jax.vmap(one)(jax.random.split(key, n_rep))
    sd = np.std(np.asarray(g), axis=0)
    np.testing.assert_allclose(np.mean(err_pairs, 0), sd, rtol=0.05)
    assert np.all(np.mean(err_naive, 0) > 5 * sd)  # ignoring the pairing overstates the error
    np.testing.assert_allclose(np.mean(g, 0), 0.005, atol=4 * sd.max() / np.sqrt(n_rep))


def test_multiplicative_bias_recovers_injected_m_and_c(key):
    """A linear response (I + M) g + C with per-galaxy noise common to the shears."""
    M = np.array([[0.02, -0.01], [0.005, -0.03]])
    C = np.array([1e-3, -2e-3])
    shears = np.array([[0.02, 0], [-0.02, 0], [0, 0.02], [0, -0.02], [0.01, 0.01]])
    n, R = 400, 1.9

    def catalogue(k):
        k1, k2 = jax.random.split(k)
        e_s = 0.3 * jax.random.normal(k1, (n, 2))
        noise = 0.05 * jax.random.normal(k2, (len(shears), n, 2))
        truth = R * jnp.asarray(shears @ (np.eye(2) + M).T + C)[:, None, :]
        return e_s[None] + truth + 0.1 * noise + 0.05 * noise[:1], e_s

    e, e_s = catalogue(key)
    res = shear.multiplicative_bias(shears, e, R, reference=jnp.broadcast_to(e_s, e.shape))
    for est, err, true in ((res.m, res.m_err, M), (res.c, res.c_err, C)):
        assert np.all(np.abs(np.asarray(est) - true) < 4 * np.asarray(err))
    # shapes common to every shear cancel exactly in the slopes, and against the reference in c
    np.testing.assert_allclose(res.dm_err, res.m_err, rtol=1e-10)
    assert np.all(np.asarray(res.dc_err) < 0.5 * np.asarray(res.c_err))
    # errors agree with the scatter over replicates (the fit vmaps over catalogues)
    ms = jax.jit(jax.vmap(lambda k: shear.multiplicative_bias(shears, catalogue(k)[0], R).m))(jax.random.split(key, 400))
    np.testing.assert_allclose(np.asarray(res.m_err), np.std(np.asarray(ms), axis=0), rtol=0.15)
    # one shear along g1: only m_11, m_21 are determined, no intercept
    one = shear.multiplicative_bias(shears[:1], e[:1], R)
    assert np.all(np.isnan(one.m[:, 1])) and np.all(np.isnan(one.c))
    np.testing.assert_allclose(one.m[:, 0], (e[0].mean(0) / (R * 0.02) - np.array([1, 0])), rtol=1e-12)
    # failures: a galaxy failing at any shear is dropped at every shear
    valid = np.ones((len(shears), n), bool)
    valid[2, 5] = valid[0, 9] = False
    bad = np.asarray(e).copy()
    bad[2, 5] = np.nan
    r2 = shear.multiplicative_bias(shears, bad, R, valid=valid)
    assert int(r2.n_used) == n - 2 and int(r2.n_failed) == 2
    keep = np.ones(n, bool)
    keep[[5, 9]] = False
    np.testing.assert_allclose(r2.m, shear.multiplicative_bias(shears, np.asarray(e)[:, keep], R).m, rtol=1e-12)
    with pytest.raises(ShapesValueError, match="do not determine"):
        shear.multiplicative_bias([[0.02, 0], [0.02, 0]], e[:2], R, intercept=True)
    with pytest.raises(ShapesValueError, match="non-finite"):
        shear.multiplicative_bias(shears, bad, R)
    with pytest.raises(ShapesShapeError, match="e must be"):
        shear.multiplicative_bias(shears, e[:2], R)
    with pytest.raises(ShapesValueError, match="g must lie inside"):
        shear.multiplicative_bias([[1.2, 0]], e[:1], R)


def test_predicted_bias_of_analytic_bias_functions():
    """b = κ e on a ring gives m = κ I exactly, c = 0; b = const gives m = 0, c = b/R."""
    ring = sims.ring(16, 0.3, angle0=0.2)
    R = shear.responsivity_ring(0.3)
    p = shear.predicted_bias(lambda e: 0.01 * e, ring, R)
    np.testing.assert_allclose(p.m, 0.01 * np.eye(2), atol=1e-15)
    np.testing.assert_allclose(p.c, 0.0, atol=1e-17)
    p = shear.predicted_bias(lambda e: jnp.array([1e-3, -2e-3]) + 0 * e, ring, R)
    np.testing.assert_allclose(p.m, 0.0, atol=1e-17)
    np.testing.assert_allclose(p.c, np.array([1e-3, -2e-3]) / R, rtol=1e-14)
    # a 1-D bias b1 = κ e1 on the 1-D population: m11 = κ exactly, nothing else
    nodes, w = shear.prior_quadrature_1d(0.3, 64)
    p = shear.predicted_bias(lambda e: jnp.array([0.01 * e[0], 0.0]), nodes, shear.responsivity_1d(0.3), weights=w)
    np.testing.assert_allclose(p.m, [[0.01, 0], [0, 0]], atol=1e-15)
    # calibrate undoes a known m, c
    est = shear.ShearEstimate(jnp.array([0.0102, -0.001]), jnp.array([1e-4, 1e-4]), R, 10, 0)
    pb = shear.PredictedBias(jnp.array([[0.02, 0.0], [0.0, 0.0]]), jnp.array([0.0, -0.001]))
    np.testing.assert_allclose(shear.calibrate(est, pb).g, [0.01, 0.0], atol=1e-15)
    with pytest.raises(ShapesShapeError, match="weights"):
        shear.predicted_bias(lambda e: e, ring, R, weights=jnp.ones(3))


def test_galaxy_bias_prediction_matches_finite_differences_and_isotropy():
    """Autodiff through lens and noise_bias = central differences of the ring-averaged bias."""
    sigma = float(sims.noise_sigma_for_snr(40.0))
    ring = sims.ring(8, 0.3)  # reflection-symmetric (angle0 = 0)
    R = shear.responsivity_ring(0.3)
    bias_fn = shear.galaxy_bias_fn(sigma)
    p = shear.predicted_bias(bias_fn, ring, R)
    bias_at = jax.jit(jax.vmap(bias_fn))
    h = 1e-4
    for j in range(2):
        dg = h * jnp.eye(2)[j]
        fd = (bias_at(lens(ring, dg)).mean(0) - bias_at(lens(ring, -dg)).mean(0)) / (2 * h * R)
        np.testing.assert_allclose(p.m[:, j], fd, rtol=1e-6, atol=1e-10)
    # the global correction R (m g + c) is the ring-averaged bias at the lensed truth to O(g^2)
    g = jnp.array([0.01, 0.0])
    mean_b = bias_at(lens(ring, g)).mean(0)
    np.testing.assert_allclose(mean_b, R * (p.m @ g + p.c), rtol=5e-3, atol=1e-9)  # 1.4e-3 here
    # 90-degree symmetry of the pixel grid: b(-e) = -b(e), so a full ring has c = 0; reflection
    # symmetry kills m_12 and m_21. The grid is not 45-degree symmetric: m_22 != m_11.
    np.testing.assert_allclose(p.c, 0.0, atol=1e-15)
    assert abs(float(p.m[0, 1])) < 1e-12 and abs(float(p.m[1, 0])) < 1e-12
    assert float(p.m[0, 0]) < 0 and float(p.m[1, 1]) < 0
    assert abs(float(p.m[1, 1] - p.m[0, 0])) > 0.1 * abs(float(p.m[0, 0]))
    with pytest.raises(ShapesValueError, match="terms must be"):
        shear.galaxy_bias_fn(sigma, terms="second")


# --------------------------------------------------------------------------------------
# Measured vs predicted, with the paired (±g, antithetic-noise) design
# --------------------------------------------------------------------------------------

#: default-run settings: 16 base galaxies x 4 stamps, one BFGS start (identical fits at S/N 40)
_SHORT = dict(n_starts=1, batch_size=64)


@pytest.fixture(scope="module")
def example():
    return _load("shear_bias")


@pytest.mark.slow  # a long statistical run: in `-m slow`, out of the default run
@pytest.mark.xdist_group("shear_example")  # one worker: the example's fit programs traced once
def test_example_ring_mle_measured_m_matches_prediction(example):
    """The example's ring test (ν = 40, MLE): measured m11 (noise part) within 2σ of the prediction."""
    out = example.main(n_base=16, snr=40.0, **_SHORT)
    s, test = out["summary"], out["test"]
    raw = s["raw"]
    assert int(raw.n_used) == 64 and int(raw.n_failed) == 0
    m_noise = float(raw.m[0, 0] - raw.m_ref[0, 0])
    err = float(raw.dm_err[0, 0])
    assert abs(m_noise - float(test.predicted.m[0, 0])) < 2 * err
    # the noise-free part is the exact ring non-linearity, -g^2 (1-e^2)(2-3e^2)/(2-e^2)
    np.testing.assert_allclose(raw.m_ref[0, 0], shear.ring_mean_e1(0.3, 0.01) / (0.01 * test.responsivity) - 1, rtol=1e-8)
    assert abs(float(raw.m[1, 0])) < 3 * float(raw.m_err[1, 0])  # m_21 = 0 (isotropy)
    assert np.all(np.isnan(raw.m[:, 1])) and np.all(np.isnan(raw.c))  # g_2 = 0: not determined
    # estimators share the noise: their differences are measured far better than each
    for name in ("per_galaxy", "global_"):
        assert float(s[name + "_vs_raw"].dm_err[0, 0]) < 0.2 * err
    # the global correction moves m by exactly the predicted m (100% correlated with raw)
    gl = s["global_"]
    np.testing.assert_allclose(gl.m[0, 0], raw.m[0, 0] - test.predicted.m[0, 0], rtol=1e-10)


@pytest.mark.xdist_group("shear_example")  # one worker: the example's fit programs traced once
def test_paired_design_is_the_plus_minus_g_design_and_isotropy(example):
    """Rotated partners with rotated noise = the same galaxy at -g with the same noise, so c = 0
    by construction; m_12, m_21 consistent with zero; m_22 measured (g_2 != 0) vs its prediction."""
    g = 0.01
    shears = [(g, 0.0), (-g, 0.0), (0.0, g), (0.0, -g)]
    t = example.shear_test(jax.random.PRNGKey(11), example.ring_base(16), shears, 40.0, corrections=False, predict=False, **_SHORT)
    # stamp (-e, R n) at +g is the rotated stamp (e, n) at -g: the fits are exact negatives
    raw = np.asarray(t.raw)
    np.testing.assert_allclose(raw[0, 2::4], -raw[1, 0::4], atol=1e-9)
    res = shear.multiplicative_bias(t.shears, t.raw, t.responsivity, valid=t.valid, reference=t.e_true, group_size=4)
    assert np.all(np.abs(np.asarray(res.c)) < 1e-10)
    for i, j in ((0, 1), (1, 0)):
        assert abs(float(res.m[i, j] - res.m_ref[i, j])) < 3 * float(res.dm_err[i, j])
    for i in range(2):
        assert np.isfinite(float(res.m[i, i])) and float(res.dm_err[i, i]) > 0


@pytest.mark.xdist_group("shear_example")  # one worker: the example's fit programs traced once
def test_additive_bias_consistent_with_zero(example):
    """Independent noise for the 90-degree partners: c is measured (not cancelled) and is zero.

    The per-group values are heavy-tailed (kurtosis 3-7), so 64 groups, not 16, for the error."""
    g = 0.01
    t = example.shear_test(jax.random.PRNGKey(12), example.ring_base(64), [(g, 0.0), (-g, 0.0)], 40.0,
                           rotate_noise=False, corrections=False, predict=False, **_SHORT)
    res = shear.multiplicative_bias(t.shears, t.raw, t.responsivity, valid=t.valid, reference=t.e_true, group_size=4)
    assert np.all(np.isnan(res.m[:, 1]))
    for i in range(2):
        assert np.isfinite(float(res.c[i])) and abs(float(res.c[i])) < 3 * float(res.dc_err[i])
    assert abs(float(res.m[1, 0] - res.m_ref[1, 0])) < 3 * float(res.dm_err[1, 0])


@pytest.mark.xdist_group("shear_example")  # one worker: the example's fit programs traced once
def test_1d_population_mle_short(example):
    """1-D population (e1 fits), ν = 40: measured m within 2σ of the prediction on the same galaxies."""
    base = example.population_base_1d(16)
    R = shear.responsivity_1d(0.3)
    t = example.shear_test(jax.random.PRNGKey(13), base, [(0.01, 0.0)], 40.0, free="e1", responsivity=R,
                           corrections=False, **_SHORT)
    s = shear.multiplicative_bias(t.shears, t.raw, R, valid=t.valid, reference=t.e_true, group_size=4)
    assert int(s.n_failed) == 0
    m_noise = float(s.m[0, 0] - s.m_ref[0, 0])
    assert abs(m_noise - float(t.predicted.m[0, 0])) < 2 * float(s.dm_err[0, 0])
    np.testing.assert_allclose(t.predicted.m[1:, :], 0.0, atol=1e-15)  # the 1-D bias has no e2 part


# --------------------------------------------------------------------------------------
# Slow: σ_m ≤ 5e-4
# --------------------------------------------------------------------------------------


def _noise_part(b):
    return float(b.m[0, 0] - b.m_ref[0, 0]), float(b.dm_err[0, 0])


@pytest.mark.slow
def test_ring_mle_m11_to_5e_4(example):
    t = example.shear_test(jax.random.PRNGKey(21), example.ring_base(512), [(0.01, 0.0)], 40.0)
    raw = example.summarise(t)["raw"]
    m, err = _noise_part(raw)
    print(f"ring MLE nu=40: m11 = {m:+.5f} +- {err:.5f}, predicted {float(t.predicted.m[0, 0]):+.5f}")
    assert err <= 5e-4
    assert abs(m - float(t.predicted.m[0, 0])) < 2 * err
    assert abs(float(raw.m[1, 0])) < 3 * float(raw.m_err[1, 0])


@pytest.mark.slow
def test_1d_population_mle_m_at_snr_40(example):
    """1-D MLE, 8192 x 4 stamps (one start: identical fits at S/N 40, ~4 min).

    σ_m ≤ 5e-4 is NOT reached here: the per-unit scatter is dominated by the rare |e1| > 0.6
    galaxies (at 512 base galaxies the 12 with |e1| > 0.6 carry 90% of the variance), so the
    error falls more slowly than 1/sqrt(N) as the stratified sample reaches further into the tail.
    """
    R = shear.responsivity_1d(0.3)
    t = example.shear_test(jax.random.PRNGKey(22), example.population_base_1d(8192), [(0.01, 0.0)], 40.0,
                           free="e1", responsivity=R, corrections=False, n_starts=1, batch_size=1024)
    raw = shear.multiplicative_bias(t.shears, t.raw, R, valid=t.valid, reference=t.e_true, group_size=4)
    m, err = _noise_part(raw)
    print(f"1-D MLE nu=40: m = {m:+.5f} +- {err:.5f}, predicted {float(t.predicted.m[0, 0]):+.5f}, failed {int(raw.n_failed)}")
    assert err <= 1.5e-3
    # against the prediction on the same galaxies: the MLE's ∂b/∂g oscillates for |e1| ≳ 0.8
    # (sub-pixel minor axis), so a finite sample's value scatters about the population one
    # (quadrature: 5.6e-4) by ~1e-3 with the sample size
    assert abs(m - float(t.predicted.m[0, 0])) < 2 * err


@pytest.mark.slow
def test_ring_map_prior_bias_is_removed_at_snr_40(example):
    """MAP, prior A: the prior-induced m is predicted, and the per-galaxy correction removes most of it."""
    t = example.shear_test(jax.random.PRNGKey(23), example.ring_base(256), [(0.01, 0.0)], 40.0,
                           prior=ns.EllipticityPrior(0.3))
    s = example.summarise(t)
    m_raw, err = _noise_part(s["raw"])
    m_pg, _ = _noise_part(s["per_galaxy"])
    print(f"ring MAP A nu=40: raw {m_raw:+.5f} +- {err:.5f}, predicted {float(t.predicted.m[0, 0]):+.5f}, per-galaxy {m_pg:+.5f}")
    assert abs(m_raw) > 10 * err  # the prior's bias is really there
    assert abs(m_raw - float(t.predicted.m[0, 0])) < 3 * err
    assert abs(m_pg) < 0.2 * abs(m_raw)


def test_integer_arguments_get_a_typed_error_naming_the_argument_and_its_bound():
    """Every integer argument goes through ``errors.check_integer``: a bool, a fraction, a string,
    None or a number below the bound is a ShapesValueError naming the argument and its bound,
    never a bare TypeError from ``int()``; an integral float is accepted."""
    from numpyro_shapes.catalogue import make_config
    from numpyro_shapes.errors import check_integer
    from numpyro_shapes.hierarchical import shear_moments

    calls = {
        "n must be an integer >= 2": lambda v: shear.prior_quadrature_1d(0.3, n=v),
        "n must be an integer >= 1": lambda v: shear.quantile_population_1d(0.3, v),
        "n must be an integer >= 2,": lambda v: sims.ring(v, 0.3),
        "chunk_size must be an integer >= 1": lambda v: make_config(chunk_size=v),
        r"order must be an integer >= 3 \(Gauss–Hermite": lambda v: shear_moments(None, None, order=v),
    }
    for match, call in calls.items():
        for bad in (True, 2.5, "big", None, -1):
            with pytest.raises(ShapesValueError, match=match):
                call(bad)
    assert check_integer("k", 4.0, minimum=1) == 4 and type(check_integer("k", np.int64(3), minimum=3)) is int
    assert len(sims.ring(4.0, 0.3)) == 4
