"""Tabulated 1-D fitter and bias terms (numpyro_shapes.reproduce.tab1d) against the exact engines.

* the Taylor table reproduces the renderer at random e up to e_max (truncation ~Δt^(K+1));
* fit_1d agrees with fit_map (robust) on the same stamps: same statuses, e to 1e-8; and its
  modes are stationary points of the exact log density (all four component/prior cases);
* bias_1d agrees with bias.second_order_bias at random e (up to e_max) and σ/flux ≠ 1;
* NaN stamps are flagged without touching the others; bad arguments raise typed errors.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from numpyro_shapes import EllipticityPrior1D, fit_map, galaxy_model, sims
from numpyro_shapes.bias import second_order_bias
from numpyro_shapes.errors import ShapesShapeError, ShapesValueError
from numpyro_shapes.fit import FitStatus
from numpyro_shapes.reproduce import tab1d


def _e0(comp):
    return jnp.array([0.3, 0.0]) if comp == 1 else jnp.array([0.0, 0.3])


FLUX = float(sims.PAPER.flux(jnp.array([0.3, 0.0])))


pytestmark = pytest.mark.xdist_group("tab1d")  # one worker builds the tables and compiles their fits


@pytest.fixture(scope="module")
def tables():
    return {c: tab1d.build_table(c) for c in (1, 2)}


def _exact_images(tab, es, quad_order=None):
    qo = tab.quad_order if quad_order is None else quad_order
    f = jax.jit(jax.vmap(lambda x: tab1d.unit_image(x, tab.component, sims.PAPER, qo).ravel()))
    return np.asarray(f(jnp.asarray(es)))


@pytest.mark.parametrize("comp", [1, 2])
def test_taylor_table_reproduces_the_renderer_up_to_e_max(tables, comp):
    tab = tables[comp]
    rng = np.random.default_rng(comp)
    es = np.concatenate([rng.uniform(-tab.e_max, tab.e_max, 40), [tab.e_max, -tab.e_max, 0.9985, -0.997, 0.3]])
    exact = _exact_images(tab, es)
    g = np.clip(np.round((np.arctanh(es) + tab.t_max) / tab.spacing).astype(int), 0, len(tab.nodes) - 1)
    delta = es - np.asarray(tab.nodes)[g]
    assert np.all(np.abs(delta) <= 0.5 * (np.asarray(tab.hi) - np.asarray(tab.lo))[g] * (1 + 1e-9))
    c = np.asarray(tab.coef)[g]
    rec = np.einsum("nkp,nk->np", c, delta[:, None] ** np.arange(c.shape[1]))
    peak = float(np.max(exact))
    assert np.max(np.abs(rec - exact)) < 1e-12 * peak
    # the |u|^2 polynomial is the square of the same Taylor polynomial
    sq = np.asarray(tab.sq)[g]
    np.testing.assert_allclose(np.einsum("nj,nj->n", sq, delta[:, None] ** np.arange(sq.shape[1])), np.sum(rec**2, axis=1), rtol=1e-13)
    # the table's quadrature order is adequate up to e_max: 16 more nodes change < 1e-10 of the peak
    edge = np.array([tab.e_max, -tab.e_max, 0.99])
    assert np.max(np.abs(_exact_images(tab, edge) - _exact_images(tab, edge, tab.quad_order + 16))) < 1e-10 * peak


def _stamps(comp, key, needle=True):
    """12 stamps at each of S/N 7, 10, 40 (per-stamp noise), plus a needle stamp."""
    e0 = _e0(comp)
    snrs = np.repeat([7.0, 10.0, 40.0], 12)
    sig = np.asarray(sims.noise_sigma_for_snr(jnp.asarray(snrs)))
    clean = np.asarray(sims.noiseless_stamps(e0, flux=FLUX).image)[0]
    noise = np.asarray(jax.random.normal(key, (len(snrs),) + clean.shape))
    images = clean[None] + sig[:, None, None] * noise
    if needle:  # noiseless galaxy at |e| = 0.9998: the supremum lies beyond e_max = 0.999
        u = np.asarray(tab1d.unit_image(jnp.asarray(0.9998), comp, sims.PAPER, 64))
        images = np.concatenate([images, (FLUX * u)[None]])
        sig = np.concatenate([sig, sig[-1:]])
    return images, sig


@pytest.mark.parametrize("comp, prior_sigma_e", [(1, None), pytest.param(2, 0.3, marks=pytest.mark.slow)])
def test_fit_1d_agrees_with_fit_map(tables, key, comp, prior_sigma_e):
    tab = tables[comp]
    images, sig = _stamps(comp, jax.random.fold_in(key, comp))
    r = tab1d.fit_1d(tab, images, sig, flux=FLUX, prior_sigma_e=prior_sigma_e)
    kw = dict(flux=FLUX, free=f"e{comp}", quad_order=tab.quad_order, n_starts=1, maxiter=20)
    if prior_sigma_e is not None:
        kw["prior"] = EllipticityPrior1D(prior_sigma_e)
    m = fit_map(galaxy_model, images, noise_sigma=sig, **kw)
    np.testing.assert_array_equal(r.status, np.asarray(m.status))
    assert r.status[-1] == FitStatus.ON_BOUNDARY  # the needle
    both = r.converged & np.asarray(m.converged)
    assert both.sum() >= 30
    np.testing.assert_allclose(r.e[both], np.asarray(m.params[f"e{comp}"])[both], rtol=0, atol=1e-8)
    np.testing.assert_allclose(r.log_density[both], np.asarray(m.log_density)[both], rtol=1e-10)
    np.testing.assert_allclose(r.curvature[both], np.asarray(m.hessian)[both, 0, 0], rtol=1e-6)
    assert np.all(np.isnan(r.e[~r.converged]))


@pytest.mark.parametrize("comp", [1, 2])
def test_fit_1d_modes_are_stationary_points_of_the_exact_density(tables, key, comp):
    """MLE and MAP: exact ∂ log p = 0 (to 1e-7 posterior widths) and −∂² log p = curvature."""
    tab = tables[comp]
    images, sig = _stamps(comp, jax.random.fold_in(key, 10 + comp), needle=False)

    def logp(x, d, s, w):
        r = d - FLUX * tab1d.unit_image(x, comp, sims.PAPER, tab.quad_order).ravel()
        return -0.5 * jnp.sum(r * r) / s**2 + w * (jnp.log1p(-x * x) - x * x / (2 * 0.3**2))

    g = jax.jit(jax.vmap(jax.grad(logp), in_axes=(0, 0, 0, None)))
    h = jax.jit(jax.vmap(jax.hessian(logp), in_axes=(0, 0, 0, None)))
    flat = jnp.asarray(images.reshape(len(sig), -1))
    for pse, w in ((None, 0.0), (0.3, 1.0)):
        r = tab1d.fit_1d(tab, images, sig, flux=FLUX, prior_sigma_e=pse)
        ok = r.converged
        assert ok.sum() >= 30
        x = jnp.asarray(r.e[ok])
        hh = -np.asarray(h(x, flat[ok], jnp.asarray(sig[ok]), w))
        gg = np.asarray(g(x, flat[ok], jnp.asarray(sig[ok]), w))
        assert np.all(np.abs(gg) / np.sqrt(hh) < 1e-7)
        np.testing.assert_allclose(r.curvature[ok], hh, rtol=1e-8)


@pytest.mark.parametrize("comp, prior_sigma_e", [(1, 0.3), (2, None)])
def test_bias_1d_matches_second_order_bias(tables, comp, prior_sigma_e):
    """Relative 1e-8: the Hermite interpolation error is ≲ 1e-12 (Δt^10), the exact engine's own
    rounding near |e| → 1 (4th derivatives of a near-degenerate profile) ~1e-10."""
    btab = tab1d.build_bias_table(comp, prior_sigma_e=prior_sigma_e, table=tables[comp])
    rng = np.random.default_rng(7 + comp)
    es = np.concatenate([rng.uniform(-0.999, 0.999, 6), [0.3, -0.95, 0.995, -0.9989, 0.999]])
    for sigma, flux in ((1.0, 1.0), (0.07, 3.9), (0.3, 2.2)):
        b = tab1d.bias_1d(btab, es, sigma, flux=flux)
        kw = dict(noise_sigma=sigma, flux=jnp.asarray(flux), free=f"e{comp}", quad_order=btab.quad_order)  # traced: one compile
        if prior_sigma_e is not None:
            kw["prior"] = EllipticityPrior1D(prior_sigma_e)
        for i, x in enumerate(es):
            ex = second_order_bias(galaxy_model, {f"e{comp}": x}, **kw)
            pairs = ((b.first, ex.first_order), (b.prior, ex.prior), (b.intrinsic, ex.intrinsic),
                     (b.intrinsic_prior, ex.intrinsic_prior), (b.bias_on_bias, ex.bias_on_bias),
                     (b.bias_on_bias_prior, ex.bias_on_bias_prior), (b.fisher, ex.fisher))
            for mine, ref in pairs:
                np.testing.assert_allclose(mine[i], float(ref), rtol=1e-8, atol=1e-300)
            np.testing.assert_allclose(b.correction[i], float(ex.correction), rtol=1e-8)
            np.testing.assert_allclose(b.residual_first_corrected[i], float(ex.residual_first_corrected), rtol=1e-8)
    # exact homogeneity: first order ∝ (σ/S)², second order ∝ (σ/S)⁴ (to rounding of the
    # cancelling sums in the second-order closed forms, ~1e-12)
    b1, b2 = tab1d.bias_1d(btab, es, 1.0, flux=1.0), tab1d.bias_1d(btab, es, 0.07, flux=3.9)
    k = (0.07 / 3.9) ** 2
    for name in ("first", "prior"):
        np.testing.assert_allclose(getattr(b2, name), k * getattr(b1, name), rtol=1e-13)
    for name in ("intrinsic", "intrinsic_prior", "bias_on_bias", "bias_on_bias_prior"):
        np.testing.assert_allclose(getattr(b2, name), k**2 * getattr(b1, name), rtol=1e-10)
    assert np.all(np.isnan(tab1d.bias_1d(btab, [0.9995, np.nan], 1.0, flux=1.0).first))


def test_nan_stamp_is_flagged_and_isolated(tables, key):
    tab = tables[1]
    images, sig = _stamps(1, key, needle=False)
    images, sig = np.concatenate([images] * 3), np.concatenate([sig] * 3)  # 108 stamps: two chunks of 64
    ref = tab1d.fit_1d(tab, images, sig, flux=FLUX, batch_size=64)
    bad = images.copy()
    bad[3, 4, 5] = np.nan
    bad[70, 0, 0] = np.inf
    r = tab1d.fit_1d(tab, bad, sig, flux=FLUX, batch_size=64)
    assert r.status[3] == FitStatus.NON_FINITE and r.status[70] == FitStatus.NON_FINITE
    assert np.isnan(r.e[3]) and np.isnan(r.log_density[70])
    keep = np.setdiff1d(np.arange(len(sig)), [3, 70])
    np.testing.assert_array_equal(r.status[keep], ref.status[keep])
    np.testing.assert_array_equal(r.e[keep], ref.e[keep])


def test_bad_arguments_raise_typed_errors(tables):
    tab = tables[1]
    img = np.zeros((3, 10, 10))
    with pytest.raises(ShapesValueError, match="component"):
        tab1d.build_table(3)
    with pytest.raises(ShapesValueError, match="component"):
        tab1d.build_bias_table(0)
    with pytest.raises(ShapesValueError, match="noise_sigma"):
        tab1d.fit_1d(tab, img, 0.0, flux=FLUX)
    with pytest.raises(ShapesValueError, match="flux"):
        tab1d.fit_1d(tab, img, 1.0, flux=-1.0)
    with pytest.raises(ShapesShapeError, match="images"):
        tab1d.fit_1d(tab, np.zeros((3, 8, 10)), 1.0, flux=FLUX)
    with pytest.raises(ShapesShapeError, match="noise_sigma"):
        tab1d.fit_1d(tab, img, np.ones(2), flux=FLUX)
    with pytest.raises(ShapesValueError, match="prior_sigma_e"):
        tab1d.fit_1d(tab, img, 1.0, flux=FLUX, prior_sigma_e=0.0)
    with pytest.raises(ShapesValueError, match="e_max"):
        tab1d.build_table(1, e_max=1.0)
