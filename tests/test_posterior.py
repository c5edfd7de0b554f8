"""Per-galaxy posteriors (NUTS, laplace-is), consistency checks and SBC.

Exact references: a linear-Gaussian model (posterior Gaussian in closed form, Laplace exact)
and a LogNormal site with a flat likelihood (posterior = prior: checks the unconstrained-space
Jacobian). Statistical assertions are in units of Monte Carlo standard errors.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import pytest

import numpyro_shapes as ns
from numpyro_shapes import posterior
from numpyro_shapes.errors import ShapesPrecisionError, ShapesShapeError, ShapesValueError

A = np.array([[math.cos(0.7 * i), math.sin(0.3 * i) + 0.2] for i in range(16)])
PRIOR_SD = 0.7
#: NUTS settings shared by the galaxy tests (one compilation).
GALAXY_NUTS = dict(num_warmup=200, num_samples=250, num_chains=2)


def linear_model(image=None, *, noise_sigma, shape=(4, 4)):
    """image = A θ + N(0, σ²), θ ~ N(0, PRIOR_SD² I): the posterior is Gaussian in closed form."""
    theta = numpyro.sample("theta", dist.Normal(0.0, PRIOR_SD).expand([2]).to_event(1))
    mean = (jnp.asarray(A) @ theta).reshape(shape)
    numpyro.sample("image", dist.Normal(mean, noise_sigma).to_event(2), obs=image)


def exact_linear_posterior(y, sigma):
    prec = A.T @ A / sigma**2 + np.eye(2) / PRIOR_SD**2
    cov = np.linalg.inv(prec)
    return cov @ A.T @ y.reshape(-1) / sigma**2, cov


def lognormal_model(image=None, *, noise_sigma, shape=(2, 2), s_sd=0.5):
    """A positive site and a likelihood that does not depend on it: posterior = LogNormal(0, s_sd)."""
    s = numpyro.sample("s", dist.LogNormal(0.0, s_sd))
    numpyro.sample("image", dist.Normal(jnp.zeros(shape) + 0.0 * s, noise_sigma).to_event(2), obs=image)


@pytest.fixture(scope="module")
def linear_data():
    key = jax.random.PRNGKey(3)
    theta = np.array([[0.3, -0.5], [1.0, 0.2], [-0.4, 0.8]])
    sigma = 0.4
    y = (theta @ A.T).reshape(-1, 4, 4) + sigma * np.asarray(jax.random.normal(key, (3, 4, 4)))
    return y, sigma


def _mc_se(idata):
    """Per-galaxy, per-parameter MC standard error of the posterior mean."""
    t, lw, _ = posterior.draws(idata)
    mu, cov = posterior._weighted_cov(t, lw)
    sd = np.sqrt(np.diagonal(cov, axis1=1, axis2=2))
    dg = idata["diagnostics"]
    ess = dg["ess_bulk"].values if "ess_bulk" in dg else np.repeat(dg["ess_is"].values[:, None], sd.shape[1], 1)
    return mu, sd, sd / np.sqrt(ess), ess


@pytest.mark.parametrize("method", ["nuts", "laplace-is"])
def test_linear_gaussian_posterior_matches_closed_form(linear_data, method, optimised_xla):
    y, sigma = linear_data
    idata = posterior.sample(linear_model, y, noise_sigma=sigma, method=method, num_warmup=300, num_samples=500, num_draws=2000, key=jax.random.PRNGKey(1))
    mu, sd, se, ess = _mc_se(idata)
    for g in range(3):
        m_true, c_true = exact_linear_posterior(y[g], sigma)
        z = (mu[g] - m_true) / se[g]
        assert np.all(np.abs(z) < 4.0), (method, g, z)
        var_ratio = sd[g] ** 2 / np.diag(c_true)
        assert np.all(np.abs(var_ratio - 1) < 4 * np.sqrt(2 / ess[g])), (method, g, var_ratio)
    flag = idata["diagnostics"]["mixed" if method == "nuts" else "reliable"].values
    assert flag.all()
    # ArviZ's schema: observed_data holds the stamps; log_likelihood is log p(y_g | theta) per draw
    # (closed form here: a Gaussian in A theta), with galaxy as the observation dimension
    np.testing.assert_array_equal(idata["observed_data"]["image"].values, y)
    th = np.stack([idata["posterior"]["theta"].values[0, :5, g] for g in range(3)], 1)  # (5 draws, galaxy, 2)
    r = y.reshape(1, 3, -1) - th @ A.T
    exact_ll = -0.5 * np.sum(r**2, -1) / sigma**2 - 16 * np.log(np.sqrt(2 * np.pi) * sigma)
    np.testing.assert_allclose(idata["log_likelihood"]["image"].values[0, :5], exact_ll, rtol=1e-12)
    if method == "nuts":
        import warnings

        import arviz as az

        with warnings.catch_warnings():  # three observations: Pareto k is large, the call is what is checked
            warnings.simplefilter("ignore")
            elpd = az.loo(idata)
        assert np.isfinite(float(getattr(elpd, "elpd_loo", getattr(elpd, "elpd", np.nan))))
    # the Laplace approximation is exact here: both checks pass
    fit = ns.fit_map(linear_model, y, noise_sigma=sigma, method="fast")
    np.testing.assert_allclose(np.asarray(fit.flat), [exact_linear_posterior(y[g], sigma)[0] for g in range(3)], atol=1e-9)
    table = posterior.check_consistency(idata, linear_model, y, fit=fit).table.set_index("check")
    assert table.loc["mode", "passed"] and table.loc["laplace_cov", "passed"]


@pytest.mark.parametrize("method", ["nuts", "laplace-is"])
def test_positive_site_posterior_is_the_prior_in_the_models_parameters(method, optimised_xla):
    """LogNormal(0, 0.5): mode exp(-0.25) (the MAP, in the model's parameter), mean exp(0.125).
    A sampler that forgot the log-Jacobian of the exp transform would give another mean."""
    y = np.zeros((1, 2, 2))
    idata = posterior.sample(lognormal_model, y, noise_sigma=1.0, method=method, num_warmup=400, num_samples=1000, num_draws=4000, key=jax.random.PRNGKey(5))
    fit_mode = float(idata["map"]["estimate"].values[0, 0])
    assert abs(fit_mode - math.exp(-0.25)) < 1e-8
    t, lw, _ = posterior.draws(idata)
    w = np.exp(lw[0])
    mean = float(np.sum(w * t[0, :, 0]))
    sd_true = math.sqrt((math.exp(0.25) - 1) * math.exp(0.25))
    ess = float(idata["diagnostics"]["ess_bulk"].values.min()) if method == "nuts" else float(idata["diagnostics"]["ess_is"].values[0])
    assert abs(mean - math.exp(0.125)) < 4 * sd_true / math.sqrt(ess)
    # the wrong (Jacobian-free) answer is many standard errors away
    assert abs(math.exp(0.125) - math.exp(-0.125)) > 10 * sd_true / math.sqrt(ess)


def test_mean_and_se_is_nan_without_warnings_where_undefined():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's "Degrees of freedom <= 0" / "Mean of empty slice"
        assert all(math.isnan(v) for v in posterior._mean_and_se([]))
        m, se = posterior._mean_and_se([2.0])
        assert m == 2.0 and math.isnan(se)
        m, se = posterior._mean_and_se([1.0, 2.0, 4.0])
    assert m == pytest.approx(7.0 / 3.0) and se == pytest.approx(np.std([1.0, 2.0, 4.0], ddof=1) / math.sqrt(3.0))


def data_bounded_model(image=None, *, noise_sigma):
    """A latent site whose support is built from the data (an interval up to the largest pixel)."""
    a = numpyro.sample("a", dist.Uniform(0.0, jnp.max(image)))
    numpyro.sample("image", dist.Normal(jnp.zeros_like(image) + a, noise_sigma).to_event(2), obs=image)


def test_flat_model_reads_the_sites_abstractly_and_falls_back_for_data_dependent_supports():
    """The sites' names, shapes and supports as the eager trace gives them, for the galaxy model
    (abstract trace) and for a support that depends on the traced data (eager fallback: the
    interval's bound is the data's number, not a leaked tracer)."""
    flux = float(ns.render.flux_from_peak(jnp.array([0.3, 0.0]), 1.2, 1.0))
    kw = dict(prior=ns.EllipticityPrior(0.3), size=dist.LogNormal(jnp.log(1.2), 0.5), flux=dist.Normal(flux, 10 * flux),
              centroid=dist.Normal(jnp.zeros(2), 2.0).to_event(1))
    img = ns.sims.noisy_stamps(jax.random.PRNGKey(0), jnp.array([0.3, 0.0]), snr=20.0).image[0]
    flat = posterior._flat_model(ns.galaxy_model, kw, img, 0.1)
    eager = ns.fit._latent_sites(ns.galaxy_model, kw, img, 0.1, jax.random.PRNGKey(0))
    assert flat.names == tuple(sorted(eager)) == ("centroid", "e", "flux", "size")
    assert flat.shapes == tuple(tuple(jnp.shape(eager[k]["value"])) for k in flat.names)
    assert all(type(flat.supports[k]) is type(eager[k]["fn"].support) for k in flat.names)
    y = jnp.arange(4.0).reshape(2, 2)
    flat = posterior._flat_model(data_bounded_model, {}, y, 1.0)
    assert flat.names == ("a",) and flat.shapes == ((),)
    assert not ns.fit._holds_tracer(flat.supports["a"])
    assert float(flat.supports["a"].upper_bound) == 3.0
    assert bool(flat.supports["a"](2.5)) and not bool(flat.supports["a"](3.5))


@pytest.fixture(scope="module")
def galaxy_case():
    e = np.asarray(ns.sims.population(jax.random.PRNGKey(10), 32, 0.3))
    st = ns.sims.noisy_stamps(jax.random.PRNGKey(11), e, snr=15.0)
    flux = float(ns.render.flux_from_peak(jnp.array([0.3, 0.0]), 1.2, 1.0))
    kw = dict(flux=flux, prior=ns.EllipticityPrior(0.3))
    fit = ns.fit_map(ns.galaxy_model, st.image, noise_sigma=st.noise_sigma, method="fast", **kw)
    # 2 x 250 draws: ask for ESS >= 100 (the default, 100 per chain, is for 4 x 500)
    nuts = posterior.sample(ns.galaxy_model, st.image, noise_sigma=st.noise_sigma, method="nuts", fit=fit, key=jax.random.PRNGKey(2), ess_min=100, **GALAXY_NUTS, **kw)
    lis = posterior.sample(ns.galaxy_model, st.image, noise_sigma=st.noise_sigma, method="laplace-is", fit=fit, num_draws=2000, key=jax.random.PRNGKey(3), **kw)
    return dict(e=e, st=st, kw=kw, fit=fit, nuts=nuts, lis=lis)


@pytest.mark.slow  # a long statistical run: in `-m slow`, out of the default run
@pytest.mark.xdist_group("galaxy_nuts")  # one worker builds galaxy_case and compiles the NUTS runner once
def test_galaxy_laplace_is_agrees_with_nuts(galaxy_case):
    nuts, lis = galaxy_case["nuts"], galaxy_case["lis"]
    assert nuts["posterior"]["e"].dims == ("chain", "draw", "galaxy", "e_dim_0")
    mu_n, sd_n, se_n, _ = _mc_se(nuts)
    mu_i, sd_i, se_i, _ = _mc_se(lis)
    trusted = nuts["diagnostics"]["mixed"].values & lis["diagnostics"]["reliable"].values
    # enough galaxies to compare: most chains pass ESS >= 100 from 2 x 250 draws and most IS
    # weights are reliable (a floor, not a count that one seed gave)
    assert trusted.sum() >= 16, (nuts["diagnostics"]["mixed"].values.sum(), lis["diagnostics"]["reliable"].values.sum())
    z = (mu_n - mu_i)[trusted] / np.hypot(se_n, se_i)[trusted]
    assert np.all(np.abs(z) < 4.5), z
    # chi-square of the z's: consistent with pure Monte Carlo noise
    assert np.sum(z**2) < z.size + 5 * math.sqrt(2 * z.size)
    assert np.all(np.abs(sd_n[trusted] / sd_i[trusted] - 1) < 0.15)


@pytest.mark.slow  # a long statistical run: in `-m slow`, out of the default run
@pytest.mark.xdist_group("galaxy_nuts")
def test_map_matches_the_posterior_mode_and_the_check_can_fail(galaxy_case):
    c = galaxy_case
    table = posterior.check_consistency(c["nuts"], ns.galaxy_model, c["st"].image, fit=c["fit"], truth=c["e"], **c["kw"]).table.set_index("check")
    assert table.loc["mode", "passed"], table.loc["mode"]
    assert {"bias[e[0]] corrected_map", "mse[e[1]] posterior_mean", "smallest_mse[e[0]]"} <= set(table.index)
    # a MAP displaced by a fraction of the posterior width is caught
    bad = c["nuts"].copy()
    bad.map["estimate"] = bad.map["estimate"] + 0.02
    bad_fit = c["fit"]._replace(flat=c["fit"].flat + 0.02)
    t2 = posterior.check_consistency(bad, ns.galaxy_model, c["st"].image, fit=bad_fit, **c["kw"]).table.set_index("check")
    assert not t2.loc["mode", "passed"] and t2.loc["mode", "n_failed"] > 0


def test_laplace_covariance_check_fails_for_a_skewed_posterior():
    """LogNormal(0, 0.5) is far from its Laplace approximation: the covariance check says so."""
    y = np.zeros((1, 2, 2))
    idata = posterior.sample(lognormal_model, y, noise_sigma=1.0, method="laplace-is", num_draws=4000, key=jax.random.PRNGKey(9))
    fit = ns.fit_map(lognormal_model, y, noise_sigma=1.0, method="fast")
    table = posterior.check_consistency(idata, lognormal_model, y, fit=fit).table.set_index("check")
    assert table.loc["mode", "passed"]
    assert not table.loc["laplace_cov", "passed"]


def test_flags_unmixed_chains_and_unreliable_weights(optimised_xla):
    y = np.zeros((2, 2, 2))
    short = posterior.sample(lognormal_model, y, noise_sigma=1.0, method="nuts", num_warmup=10, num_samples=30, num_chains=2)
    assert not short["diagnostics"]["mixed"].values.any()  # 60 draws cannot reach ESS 200
    heavy = posterior.sample(lognormal_model, y, noise_sigma=1.0, method="laplace-is", num_draws=1000, s_sd=2.0)
    k = heavy["diagnostics"]["pareto_k"].values
    assert np.all(k > 0.7) and not heavy["diagnostics"]["reliable"].values.any()


@pytest.mark.slow  # about 3 min on 2 cores; benchmarks/posterior_figures.py runs it with 128 stamps (docs/posterior.md)
@pytest.mark.xdist_group("galaxy_nuts")  # the NUTS runner of galaxy_case (same settings, chunk of 32)
def test_sbc_two_parameter_galaxy_nuts():
    """100 stamps with e drawn from the prior at S/N 20: uniform ranks (chi-square, 10 bins).
    The default run keeps the SBC machinery checked by the overconfident case of
    ``test_sbc_laplace_is_passes_and_detects_an_overconfident_posterior`` and NUTS on the galaxy
    by the example's test (``tests/test_examples.py::test_posterior_vs_map_runs``)."""
    flux = float(ns.render.flux_from_peak(jnp.array([0.3, 0.0]), 1.2, 1.0))
    res = posterior.sbc(
        ns.galaxy_model, jax.random.PRNGKey(42), n_stamps=100, noise_sigma=float(ns.sims.noise_sigma_for_snr(20.0)),
        method="nuts", n_rank_draws=49, **GALAXY_NUTS, flux=flux, prior=ns.EllipticityPrior(0.3),
    )
    assert res.ranks.shape == (100, 2) and res.names == ["e[0]", "e[1]"]
    assert np.all(res.p_value > 1e-3), (res.chi2, res.p_value)


@pytest.mark.xdist_group("sbc_laplace")  # one worker: the two share the model and its compilation
@pytest.mark.parametrize("factor", [pytest.param(1.0, id="calibrated", marks=pytest.mark.slow),  # in -m slow
                                    pytest.param(0.5, id="overconfident", marks=pytest.mark.slow)])
def test_sbc_laplace_is_passes_and_detects_an_overconfident_posterior(factor):
    """Simulate with σ, infer with factor·σ: uniform ranks at factor 1 (the χ² test accepts);
    at factor 1/2 ranks pile up at the ends and it rejects."""

    def scaled(image=None, *, noise_sigma, factor=1.0, **kw):
        ns.galaxy_model(image, noise_sigma=noise_sigma if image is None else noise_sigma * factor, **kw)

    flux = float(ns.render.flux_from_peak(jnp.array([0.3, 0.0]), 1.2, 1.0))
    res = posterior.sbc(
        scaled, jax.random.PRNGKey(43), n_stamps=100, noise_sigma=float(ns.sims.noise_sigma_for_snr(20.0)),
        method="laplace-is", n_rank_draws=49, flux=flux, prior=ns.EllipticityPrior(0.3), factor=factor,
    )
    if factor == 1.0:
        assert np.all(res.p_value > 1e-3), (res.chi2, res.p_value)
    else:
        assert np.all(res.p_value < 1e-3), res.p_value


def test_chi2_uniformity():
    r = np.arange(1000) % 50  # exactly uniform over 0..49
    chi2, dof, p = posterior.chi2_uniformity(r[:, None], 49, bins=10)
    assert dof == 9 and chi2[0] == pytest.approx(0.0) and p[0] == pytest.approx(1.0)
    skew = np.minimum(r, 25)[:, None]
    assert posterior.chi2_uniformity(skew, 49)[2][0] < 1e-10


def test_ellipticity_draws_one_component_fills_the_fixed_component():
    e = np.array([[0.2, 0.1], [-0.1, 0.1]])
    st = ns.sims.noisy_stamps(jax.random.PRNGKey(4), e, snr=30.0)
    flux = float(ns.render.flux_from_peak(jnp.array([0.3, 0.0]), 1.2, 1.0))
    idata = posterior.sample(ns.galaxy_model, st.image, noise_sigma=st.noise_sigma, method="laplace-is", free="e1", e_fixed=(0.0, 0.1), flux=flux)
    d, lw = posterior.ellipticity_draws(idata)
    assert d.shape == (2, 256, 2) and np.all(d[..., 1] == 0.1)
    np.testing.assert_allclose(np.exp(lw).sum(-1), 1.0, rtol=1e-12)


def test_datatree_output_for_arviz_1(monkeypatch, linear_data):
    import arviz as az
    import xarray as xr

    monkeypatch.setattr(az, "__version__", "1.0.0")
    monkeypatch.delattr(az, "psislw", raising=False)  # gone from ArviZ 1.x's top level: the fallback runs
    y, sigma = linear_data
    dt = posterior.sample(linear_model, y, noise_sigma=sigma, method="laplace-is", num_draws=500)
    assert isinstance(dt, xr.DataTree) and set(dt.children) == {"posterior", "sample_stats", "log_likelihood", "observed_data", "diagnostics", "map"}  # laplace-is: no warmup group
    t, lw, names = posterior.draws(dt)
    assert t.shape == (3, 500, 2) and names == ["theta[0]", "theta[1]"]
    assert posterior.posterior_mean(dt).shape == (3, 2)


def test_bad_input():
    y = np.zeros((1, 2, 2))
    with pytest.raises(ShapesValueError, match="method"):
        posterior.sample(lognormal_model, y, noise_sigma=1.0, method="hmc")
    with pytest.raises(ShapesValueError, match="num_chains"):
        posterior.sample(lognormal_model, y, noise_sigma=1.0, num_chains=1)
    with pytest.raises(ShapesValueError, match="df"):
        posterior.sample(lognormal_model, y, noise_sigma=1.0, method="laplace-is", df=0.0)
    with pytest.raises(ShapesValueError, match="noise_sigma"):
        posterior.sample(lognormal_model, y, noise_sigma=-1.0, method="laplace-is")
    fit = ns.fit_map(lognormal_model, np.zeros((2, 2, 2)), noise_sigma=1.0, method="fast")
    with pytest.raises(ShapesShapeError, match="galaxies"):
        posterior.sample(lognormal_model, y, noise_sigma=1.0, method="laplace-is", fit=fit)
    with pytest.raises(ShapesValueError, match="n_stamps"):
        posterior.sbc(lognormal_model, jax.random.PRNGKey(0), n_stamps=3, noise_sigma=1.0, shape=(2, 2))
    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(ShapesPrecisionError, match="jax_enable_x64"):
            posterior.sample(lognormal_model, y, noise_sigma=1.0)
    finally:
        jax.config.update("jax_enable_x64", True)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["nuts", "laplace-is"])
def test_sbc_six_parameter_galaxy(method):
    """e, size, flux and centroid all free with proper priors, 200 stamps at S/N 20."""
    flux = float(ns.render.flux_from_peak(jnp.array([0.3, 0.0]), 1.2, 1.0))
    res = posterior.sbc(
        ns.galaxy_model, jax.random.PRNGKey(7), n_stamps=200, noise_sigma=float(ns.sims.noise_sigma_for_snr(20.0)),
        method=method, n_rank_draws=49, num_warmup=300, num_samples=300, num_chains=2,
        prior=ns.EllipticityPrior(0.3), size=dist.LogNormal(math.log(1.2), 0.1), flux=dist.LogNormal(math.log(flux), 0.1),
        centroid=dist.Normal(0.0, 0.3).expand([2]).to_event(1),
    )
    assert len(res.names) == 6
    assert np.all(res.p_value > 1e-3), (res.names, res.chi2, res.p_value)


def test_psis_fallback_matches_arviz():
    """The ArviZ-1.x fallback is ArviZ 0.2x's psislw, to rounding."""
    import arviz as az

    rng = np.random.default_rng(0)
    lw = np.concatenate([rng.standard_normal((3, 400)) * s for s in (0.5, 2.0, 4.0)])  # light to heavy tails
    ref, k_ref = az.psislw(lw.copy())
    out, k = posterior.psislw_numpy(lw)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-10)
    np.testing.assert_allclose(k, k_ref, rtol=1e-10)
    assert k[-1] > 0.7 > k[0]
