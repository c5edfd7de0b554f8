"""First-order noise bias: toy models with exact answers, two independent routes, scaling."""

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import pytest

from numpyro_shapes import EllipticityPrior, EllipticityPrior1D, galaxy_model
from numpyro_shapes.bias import correct, correct_global, global_bias, multivariate_second_order, noise_bias, second_order_bias
from numpyro_shapes.errors import ShapesValueError
from numpyro_shapes.render import flux_from_peak

FLUX = float(flux_from_peak(jnp.array([0.3, 0.0]), 1.2))


def _square(image=None, noise_sigma=1.0, n=5):
    """y_j = beta^2 + N(0, sigma^2), j = 1..n: the MLE is sqrt(mean(y))."""
    beta = numpyro.sample("beta", dist.Uniform(0.01, 10.0))
    numpyro.sample("image", dist.Normal(jnp.full(n, beta**2), noise_sigma).to_event(1), obs=image)


def _exact_sqrt_mean_bias(beta, s):
    """E[sqrt(ybar)] - beta with ybar ~ N(beta^2, s^2), by 200-point Gauss-Hermite."""
    z, w = np.polynomial.hermite_e.hermegauss(200)
    y = beta**2 + s * z
    return float(np.sum(w * np.sqrt(np.maximum(y, 0.0))) / np.sum(w) - beta)


@pytest.mark.parametrize("method", ["gaussian", "loglik"])
@pytest.mark.parametrize("beta,sigma,n", [(1.0, 0.1, 5), (0.7, 0.05, 3), (2.0, 0.4, 8)])
def test_square_toy_first_order_is_exact_series_term(method, beta, sigma, n):
    terms = noise_bias(_square, {"beta": beta}, noise_sigma=sigma, n=n, method=method)
    s2 = sigma**2 / n
    b1 = -s2 / (8 * beta**3)
    np.testing.assert_allclose(terms.first_order[0], b1, rtol=1e-10)
    np.testing.assert_allclose(terms.fisher[0, 0], n * 4 * beta**2 / sigma**2, rtol=1e-12)
    np.testing.assert_allclose(terms.prior, 0.0, atol=1e-14)  # flat prior
    # the exact bias differs from b1 by the second-order term -15 s^4/(128 beta^7) (+ O(s^6))
    exact = _exact_sqrt_mean_bias(beta, np.sqrt(s2))
    b2 = -15 * s2**2 / (128 * beta**7)
    assert abs(exact - b1 - b2) < 0.1 * abs(b2)
    assert abs(exact - b1) > 0.5 * abs(b2)  # and the second-order term really is there


def _expo(image=None, noise_sigma=1.0, template=None):
    """mu_p = a_p exp(beta): the MLE is log(sum a d / sum a^2); bias -1/(2F) exactly to first order."""
    beta = numpyro.sample("beta", dist.Normal(0.0, 100.0))
    numpyro.sample("image", dist.Normal(template * jnp.exp(beta), noise_sigma).to_event(1), obs=image)


def test_exponential_toy_against_closed_form_and_monte_carlo():
    a = jnp.array([0.5, 1.0, 2.0, 1.5])
    beta, sigma = 0.3, 0.2
    terms = noise_bias(_expo, {"beta": beta}, noise_sigma=sigma, template=a)
    fisher = float(jnp.sum(a**2) * np.exp(2 * beta) / sigma**2)
    np.testing.assert_allclose(terms.first_order[0], -1 / (2 * fisher), rtol=1e-10)
    # Monte Carlo of the exact MLE log(A_hat), A_hat ~ N(e^beta, sigma^2 / sum a^2)
    rng = np.random.default_rng(0)
    a_hat = np.exp(beta) + sigma / np.sqrt(float(jnp.sum(a**2))) * rng.standard_normal(2_000_000)
    est = np.log(a_hat) - beta
    mean, err = est.mean(), est.std() / np.sqrt(est.size)
    # E log(A_hat) - beta = -1/(2F) - 3/(4F^2) + ...: the second-order term from the engine
    b2 = float(second_order_bias(_expo, {"beta": beta}, noise_sigma=sigma, template=a).intrinsic)
    np.testing.assert_allclose(b2, -3 / (4 * fisher**2), rtol=1e-10)
    assert abs(mean - float(terms.first_order[0]) - b2) < 4 * err
    assert abs(mean) > 10 * err  # the bias is really detected


def _linear_gauss_prior(image=None, noise_sigma=1.0, template=None, m0=0.0, tau=1.0):
    beta = numpyro.sample("beta", dist.Normal(m0, tau))
    numpyro.sample("image", dist.Normal(template * beta, noise_sigma).to_event(1), obs=image)


def test_map_prior_shift_against_exact_posterior_mode():
    """Linear model + Gaussian prior: no noise bias; E[MAP] - beta = (m0-beta)/tau^2/(F+1/tau^2)."""
    a = jnp.linspace(0.5, 2.0, 6)
    beta, m0, tau, sigma = 0.4, 0.0, 0.5, 0.05
    terms = noise_bias(_linear_gauss_prior, {"beta": beta}, noise_sigma=sigma, template=a, m0=m0, tau=tau)
    fisher = float(jnp.sum(a**2)) / sigma**2
    np.testing.assert_allclose(terms.first_order, 0.0, atol=1e-15)
    np.testing.assert_allclose(terms.prior[0], (m0 - beta) / tau**2 / fisher, rtol=1e-12)
    exact = (m0 - beta) / tau**2 / (fisher + 1 / tau**2)
    # first order in 1/F: relative difference is 1/(F tau^2)
    np.testing.assert_allclose(terms.prior[0], exact, rtol=1.01 / (fisher * tau**2))


@pytest.mark.parametrize("free,params,prior", [
    ("e", {"e": jnp.array([-0.2, 0.4])}, EllipticityPrior(0.3)),
    ("e1", {"e1": 0.3}, EllipticityPrior1D(0.3)),
])
def test_galaxy_two_routes_agree(free, params, prior):
    kw = dict(noise_sigma=0.05, flux=FLUX, free=free, prior=prior)
    g = noise_bias(galaxy_model, params, method="gaussian", **kw)
    l = noise_bias(galaxy_model, params, method="loglik", **kw)
    np.testing.assert_allclose(g.first_order, l.first_order, rtol=1e-12, atol=1e-14 * float(jnp.max(jnp.abs(g.first_order))))
    np.testing.assert_allclose(g.fisher, l.fisher, rtol=1e-12)
    if prior is None:
        np.testing.assert_allclose(g.prior, 0.0, atol=1e-14)
    else:
        assert np.all(np.abs(np.asarray(g.prior)) > 0)


def test_galaxy_bias_scales_as_inverse_snr_squared():
    p = {"e1": 0.3}
    b1 = noise_bias(galaxy_model, p, noise_sigma=0.05, flux=FLUX, free="e1", prior=EllipticityPrior1D(0.3))
    b2 = noise_bias(galaxy_model, p, noise_sigma=0.10, flux=FLUX, free="e1", prior=EllipticityPrior1D(0.3))
    np.testing.assert_allclose(b2.first_order / b1.first_order, 4.0, rtol=1e-12)  # ∝ sigma^2 ∝ nu^-2
    np.testing.assert_allclose(b2.prior / b1.prior, 4.0, rtol=1e-12)  # F^-1 ∝ sigma^2 too


def test_six_parameter_terms_and_errors():
    import numpyro.distributions as d

    kw = dict(noise_sigma=0.05, size=d.LogNormal(0.0, 1.0), flux=d.Normal(FLUX, 100.0),
              centroid=d.Normal(jnp.zeros(2), 10.0).to_event(1))
    params = {"e": jnp.array([0.2, 0.0]), "size": 1.2, "flux": FLUX, "centroid": jnp.zeros(2)}
    t = noise_bias(galaxy_model, params, **kw)
    assert t.names == ("centroid[0]", "centroid[1]", "e[0]", "e[1]", "flux", "size")
    l = noise_bias(galaxy_model, params, method="loglik", **kw)
    np.testing.assert_allclose(t.first_order, l.first_order, rtol=1e-10, atol=1e-13)
    # symmetry: a galaxy at the stamp centre with e2 = 0 has no centroid or e2 bias
    np.testing.assert_allclose(np.asarray(t.first_order)[[0, 1, 3]], 0.0, atol=1e-12)
    with pytest.raises(ShapesValueError, match="missing"):
        noise_bias(galaxy_model, {"e": jnp.array([0.2, 0.0])}, **kw)
    with pytest.raises(ShapesValueError, match="method"):
        noise_bias(galaxy_model, {"e": jnp.array([0.2, 0.0])}, noise_sigma=0.05, flux=FLUX, method="mc")


def _square2d(image=None, noise_sigma=1.0, shape=(1, 4)):
    """The square toy on a (1, n) 'image', so fit_map can fit it."""
    beta = numpyro.sample("beta", dist.Uniform(0.01, 10.0))
    numpyro.sample("image", dist.Normal(jnp.full(shape, beta**2), noise_sigma).to_event(2), obs=image)


SQ_BETA, SQ_SIGMA, SQ_N, SQ_BAD = 1.0, 0.2, 4, 5


@pytest.fixture(scope="module")
def square_fit():
    """fit_map on 64 square-toy stamps (MLE sqrt(ybar)); stamp SQ_BAD has a NaN pixel."""
    from numpyro_shapes.fit import fit_map

    rng = np.random.default_rng(1)
    y = SQ_BETA**2 + SQ_SIGMA * rng.standard_normal((64, 1, SQ_N))
    y[SQ_BAD, 0, 1] = np.nan
    fit = fit_map(_square2d, jnp.asarray(y), noise_sigma=SQ_SIGMA, n_starts=1, shape=(1, SQ_N), nan_policy="flag")
    return fit, y


def test_correct_on_fits_and_monte_carlo_bias_removal(square_fit):
    fit, y = square_fit
    ok = np.arange(64) != SQ_BAD
    assert list(np.flatnonzero(~np.asarray(fit.converged))) == [SQ_BAD]
    s = SQ_SIGMA / np.sqrt(SQ_N)
    b_fit = np.asarray(fit.params["beta"])[ok]
    np.testing.assert_allclose(b_fit, np.sqrt(y.mean(axis=(1, 2)))[ok], rtol=1e-9)  # MLE sqrt(ybar)
    cor = correct(fit)
    b_expect = -(s**2) / (8 * b_fit**3)
    np.testing.assert_allclose(cor.noise[ok, 0], b_expect, rtol=1e-9)
    np.testing.assert_allclose(cor.estimate[ok, 0], b_fit - b_expect, rtol=1e-12)
    assert cor.second is None and not bool(cor.valid[SQ_BAD]) and np.isnan(cor.estimate[SQ_BAD, 0])

    # Monte Carlo (1e6 draws of the exact MLE) in units of its own standard error:
    # the raw MLE is biased (> 10 SE); the first-order corrected one is not (< 4 SE).
    rng = np.random.default_rng(2)
    m, n = 1_000_000, SQ_N
    ybar = SQ_BETA**2 + 0.1 * rng.standard_normal(m)
    b_hat = np.sqrt(ybar)
    terms = jax.jit(jax.vmap(lambda b: noise_bias(_square, {"beta": b}, noise_sigma=0.1 * np.sqrt(n), n=n).first_order[0]))
    corrected = b_hat - np.asarray(terms(jnp.asarray(b_hat)))
    se = b_hat.std() / np.sqrt(m)
    assert abs(b_hat.mean() - SQ_BETA) > 10 * se
    assert abs(corrected.mean() - SQ_BETA) < 4 * se


def test_correct_order_2_is_the_papers_second_order_transform(square_fit):
    """beta^(2) = beta - b1 - b2 + b1[b1] at the estimate: -s^2/8b^3, -15 s^4/128b^7, -15 s^4/64b^7."""
    fit, _ = square_fit
    ok = np.arange(64) != SQ_BAD
    s = SQ_SIGMA / np.sqrt(SQ_N)
    cor1, cor2 = correct(fit, order=1), correct(fit, order=2)
    b = np.asarray(fit.flat[:, 0])
    b1, b2, bb = -(s**2) / (8 * b**3), -15 * s**4 / (128 * b**7), -15 * s**4 / (64 * b**7)
    np.testing.assert_allclose(cor2.second.first_order[ok], b1[ok], rtol=1e-10)
    np.testing.assert_allclose(cor2.second.intrinsic[ok], b2[ok], rtol=1e-10)
    np.testing.assert_allclose(cor2.second.bias_on_bias[ok], bb[ok], rtol=1e-10)
    np.testing.assert_allclose(cor2.estimate[ok, 0], (b - b1 - b2 + bb)[ok], rtol=1e-12)
    np.testing.assert_allclose(cor2.noise, cor1.noise, rtol=1e-14)  # same first-order term
    assert list(np.asarray(cor2.valid)) == list(ok) and np.isnan(cor2.estimate[SQ_BAD, 0])
    with pytest.raises(ShapesValueError, match="order must be 1 or 2"):
        correct(fit, order=3)


def _gh_expect(f, beta, s, n_nodes=60):
    """E f(ybar), ybar ~ N(beta^2, s^2) (Gauss-Hermite; nodes stay at ybar > 0 for s <= 0.05)."""
    z, w = np.polynomial.hermite_e.hermegauss(n_nodes)
    return np.sum(w * f(np.asarray(beta)[..., None] ** 2 + s * z), axis=-1) / np.sum(w)


def test_global_correction_leaves_only_the_intrinsic_term():
    """Paper sec. 5: <beta_hat> - <b(beta_s)> keeps <b2> only; the per-galaxy correction keeps <b2 - b1[b1]>.

    Exact expectations by quadrature over a population of true beta."""
    s, n = 0.04, 4
    truth = jnp.linspace(0.8, 1.3, 6)
    kw = dict(noise_sigma=s * np.sqrt(n), n=n)
    g1 = global_bias(_square, {"beta": truth}, order=1, **kw)
    g2 = global_bias(_square, {"beta": truth}, order=2, **kw)
    t = jax.vmap(lambda b: second_order_bias(_square, {"beta": b}, **kw))(truth)
    b1 = lambda b: -(s**2) / (8 * b**3)  # noqa: E731
    mean_raw = np.mean(_gh_expect(np.sqrt, truth, s) - np.asarray(truth))
    per_galaxy = np.mean(_gh_expect(lambda y: np.sqrt(y) - b1(np.sqrt(y)), truth, s) - np.asarray(truth))
    b2_mean, bb_mean = float(np.mean(t.intrinsic)), float(np.mean(t.bias_on_bias))
    np.testing.assert_allclose(g1.mean[0], np.mean(b1(np.asarray(truth))), rtol=1e-10)
    np.testing.assert_allclose(mean_raw - g1.mean[0], b2_mean, rtol=0.02)  # global, order 1: <b2>
    np.testing.assert_allclose(per_galaxy, b2_mean - bb_mean, rtol=0.02)  # per galaxy: <b2 - b1[b1]>
    resid2 = mean_raw - float(g2.mean[0])  # global, order 2: O(s^6)
    np.testing.assert_allclose(resid2, np.mean(-315 * s**6 / (1024 * np.asarray(truth) ** 11)), rtol=0.05)
    # weights: a weighted average of the same per-sample terms
    w = jnp.arange(1.0, 7.0)
    gw = global_bias(_square, {"beta": truth}, weights=w, **kw)
    np.testing.assert_allclose(gw.mean, (w / w.sum()) @ gw.per_sample, rtol=1e-14)
    with pytest.raises(ShapesValueError, match="weights"):
        global_bias(_square, {"beta": truth}, weights=jnp.ones(3), **kw)
    with pytest.raises(ShapesValueError, match="params must be a batch"):
        global_bias(_square, {"beta": 1.0}, **kw)


def test_global_bias_of_an_antisymmetric_population_vanishes():
    """The e1 bias is odd in e1 (paper eq. 1Dm: c = 0), so <b> over +/-e_s is 0, at both orders."""
    e = jnp.array([0.1, 0.25, 0.4])
    sample = {"e1": jnp.concatenate([e, -e])}
    kw = dict(noise_sigma=0.05, flux=FLUX, free="e1", prior=EllipticityPrior1D(0.3))
    g = global_bias(galaxy_model, sample, order=2, **kw)
    np.testing.assert_allclose(g.per_sample[:3], -g.per_sample[3:], rtol=1e-10)
    assert abs(float(g.mean[0])) < 1e-12 * float(jnp.max(jnp.abs(g.per_sample)))


def test_correct_global_on_fits(square_fit):
    fit, _ = square_fit
    ok = np.arange(64) != SQ_BAD
    raw = np.asarray(fit.flat)[ok]
    # over the estimates: the mean of the per-galaxy first-order corrected estimates
    gc = correct_global(fit)
    assert int(gc.n_valid) == 63
    np.testing.assert_allclose(gc.raw_mean, raw.mean(0), rtol=1e-14)
    np.testing.assert_allclose(gc.raw_stderr, raw.std(0, ddof=1) / np.sqrt(63), rtol=1e-12)
    np.testing.assert_allclose(gc.estimate, np.nanmean(np.asarray(correct(fit).estimate), 0), rtol=1e-13)
    # over a known population of true parameters (here: one true value)
    truth = jnp.full((10, 1), SQ_BETA)
    gt = correct_global(fit, truth, order=2)
    s = SQ_SIGMA / np.sqrt(SQ_N)
    np.testing.assert_allclose(gt.bias.mean[0], -(s**2) / 8 - 15 * s**4 / 128, rtol=1e-10)
    np.testing.assert_allclose(gt.estimate, raw.mean(0) - gt.bias.mean, rtol=1e-14)
    with pytest.raises(ShapesValueError, match="truth"):
        correct_global(fit, jnp.ones((10, 2)))


def test_correct_flags_failed_fits(key):
    from numpyro_shapes import sims
    from numpyro_shapes.fit import fit_map

    st = sims.noisy_stamps(key, jnp.tile(jnp.array([0.3, 0.0]), (3, 1)), snr=30.0)
    img = st.image.at[1, 2, 2].set(jnp.nan)
    fit = fit_map(galaxy_model, img, noise_sigma=st.noise_sigma, flux=FLUX, prior=EllipticityPrior(0.3), n_starts=1, nan_policy="flag")
    cor = correct(fit)
    assert list(np.asarray(cor.valid)) == [True, False, True]
    assert np.all(np.isnan(np.asarray(cor.estimate[1])))
    with pytest.raises(ShapesValueError, match="order must be 1 or 2"):
        correct(fit, order=3)
    cor2 = correct(fit, order=2)  # 2-D: the multivariate second order, failures flagged the same way
    assert list(np.asarray(cor2.valid)) == [True, False, True]
    est2 = np.asarray(cor2.estimate)
    assert np.all(np.isnan(est2[1])) and np.all(np.isfinite(est2[[0, 2]]))
    direct = noise_bias(galaxy_model, {"e": fit.params["e"][0]}, noise_sigma=st.noise_sigma, flux=FLUX, prior=EllipticityPrior(0.3))
    np.testing.assert_allclose(cor.estimate[0], fit.flat[0] - direct.total, rtol=1e-10)
    # order 2 is the multivariate transform at the estimate, term by term
    t2 = multivariate_second_order(galaxy_model, {"e": fit.flat[2]}, noise_sigma=st.noise_sigma, flux=FLUX, prior=EllipticityPrior(0.3))
    np.testing.assert_allclose(cor2.estimate[2], fit.flat[2] - t2.correction, rtol=1e-12)
    np.testing.assert_allclose(cor2.noise[2], t2.first_order, rtol=1e-12)


def test_fit_and_correct_is_fit_map_then_correct(key, no_continuation):
    """One pass gives the two calls' fits and first-order corrections: fast rows (terms from the
    fit's own derivatives), rows refitted by the robust fallback, a flagged NaN stamp, and
    ``method="robust"`` (which is the two calls). Without the continuation pass, which would
    finish the rows meant for the fallback."""
    from numpyro_shapes import sims
    from numpyro_shapes.bias import _first_order_at_mode, fit_and_correct
    from numpyro_shapes.fit import _fit_with, fit_map

    st = sims.noisy_stamps(key, sims.population(jax.random.PRNGKey(7), 24), snr=15.0)
    img = np.array(st.image)
    img[5, 2, 2] = np.nan
    # too few steps for every galaxy: some rows go to the robust fallback (and stay its rows:
    # with the global-mode screen on, the fallback's converged modes become fast rows)
    kw = dict(noise_sigma=st.noise_sigma, flux=FLUX, prior=EllipticityPrior(0.3), method="fast", iterations=4,
              exact_steps=2, nan_policy="flag", batch_size=32, screen_gap=None)
    fit1, cor1 = fit_and_correct(galaxy_model, img, **kw)
    fit0 = fit_map(galaxy_model, img, **kw)
    cor0 = correct(fit0)
    np.testing.assert_allclose(fit1.flat, fit0.flat, rtol=0, atol=1e-13)
    assert list(np.asarray(fit1.status)) == list(np.asarray(fit0.status))
    assert list(np.asarray(cor1.valid)) == list(np.asarray(cor0.valid)) and not bool(cor1.valid[5])
    ok = np.asarray(cor0.valid)
    assert ok.sum() >= 20
    for a, b in ((cor1.estimate, cor0.estimate), (cor1.noise, cor0.noise), (cor1.prior, cor0.prior)):
        np.testing.assert_allclose(np.asarray(a)[ok], np.asarray(b)[ok], rtol=1e-10, atol=1e-14)
    assert np.all(np.isnan(np.asarray(cor1.estimate)[~ok]))
    assert cor1.names == cor0.names and cor1.second is None

    # the fused terms are really the fit's: both kinds of rows occur, and the fast rows' terms
    # (taken before the fallback overwrites anything) equal correct's at those modes
    _, (b, p), fast_rows = _fit_with(_first_order_at_mode, galaxy_model, img, **kw)
    assert fast_rows.sum() >= 10 and (~fast_rows).sum() >= 2
    rows = fast_rows & ok
    np.testing.assert_allclose(np.asarray(b)[rows], np.asarray(cor0.noise)[rows], rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(np.asarray(p)[rows], np.asarray(cor0.prior)[rows], rtol=1e-10, atol=1e-14)

    kw_r = dict(kw, method="robust")  # the fallback's settings: its compiled fit is reused
    for k in ("iterations", "exact_steps"):
        kw_r.pop(k)
    fit_r, cor_r = fit_and_correct(galaxy_model, img, **kw_r)
    np.testing.assert_allclose(cor_r.estimate, correct(fit_r).estimate, rtol=0, atol=0)


def test_correct_renders_the_fitted_stamp_shape_with_one_noise_value():
    """correct() evaluates the model without its image; with one noise value for every pixel
    the terms must still be those of the fitted 16 x 16 stamp, not galaxy_model's 10 x 10
    default (which differs by > 1e-3 here). The reference is noise_bias at each mode with
    shape=(16, 16)."""
    from numpyro_shapes import fit_map, models, profile_mixture

    e = jnp.array([[0.2, 0.1], [-0.1, 0.3]])
    exp = profile_mixture("exp")  # an exponential's wings reach past 10 x 10
    clean = jax.vmap(lambda t: models.render_mean(t, 1.5, 1.0, jnp.zeros(2), shape=(16, 16), mixture=exp))(e)
    images = clean + 2e-3 * jax.random.normal(jax.random.PRNGKey(5), clean.shape)
    kw = dict(size=1.5, flux=1.0, profile="exp")
    fit = fit_map(galaxy_model, images, noise_sigma=2e-3, method="fast", **kw)
    cor = correct(fit)
    assert fit.spec.stamp == (16, 16)
    for i in range(2):
        at = {"e": fit.params["e"][i]}
        want = noise_bias(galaxy_model, at, noise_sigma=2e-3, shape=(16, 16), **kw).first_order
        default = noise_bias(galaxy_model, at, noise_sigma=2e-3, **kw).first_order  # the 10 x 10 stamp
        np.testing.assert_allclose(np.asarray(cor.noise[i]), np.asarray(want), rtol=1e-9)
        assert float(jnp.max(jnp.abs(default - want)) / jnp.max(jnp.abs(want))) > 1e-3  # the test can tell
