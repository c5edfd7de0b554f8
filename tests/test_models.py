"""The NumPyro galaxy model: log density, simulation, handlers, plates, MCMC, errors."""

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import pytest
from numpyro import handlers
from numpyro.infer import MCMC, NUTS, Predictive
from numpyro.infer.util import log_density

from numpyro_shapes import EllipticityPrior, EllipticityPrior1D, galaxy_model, sims
from numpyro_shapes import profiles as ns_profiles
from numpyro_shapes.errors import ShapesShapeError, ShapesValueError
from numpyro_shapes.render import flux_from_peak, gaussian_image

FLUX = float(flux_from_peak(jnp.array([0.3, 0.0]), 1.2))


def _gauss_loglike(image, mean, sigma, mask=None):
    r = (image - mean) / sigma
    terms = -0.5 * r**2 - jnp.log(jnp.sqrt(2 * jnp.pi) * sigma)
    if mask is not None:
        terms = jnp.where(mask, terms, 0.0)
    return jnp.sum(terms)


def _image(key, e=(0.3, 0.0), snr=20.0):
    st = sims.noisy_stamps(key, jnp.array(e), snr=snr)
    return st.image[0], float(st.noise_sigma)


@pytest.mark.parametrize("prior", [None, EllipticityPrior(0.3)])
def test_log_density_2d_is_likelihood_plus_prior(key, prior):
    image, sigma = _image(key)
    e = jnp.array([0.25, -0.05])
    kw = dict(image=image, noise_sigma=sigma, flux=FLUX, prior=prior)
    ld, _ = log_density(galaxy_model, (), kw, {"e": e})
    mean = gaussian_image(e, 1.2, FLUX)
    lp = -jnp.log(jnp.pi) if prior is None else prior.log_prob(e)
    np.testing.assert_allclose(ld, _gauss_loglike(image, mean, sigma) + lp, rtol=1e-13)


@pytest.mark.parametrize("free", ["e1", "e2"])
def test_log_density_1d(key, free):
    image, sigma = _image(key)
    prior = EllipticityPrior1D(0.3)
    kw = dict(image=image, noise_sigma=sigma, flux=FLUX, prior=prior, free=free, e_fixed=(0.1, 0.2))
    ld, _ = log_density(galaxy_model, (), kw, {free: 0.27})
    e = jnp.array([0.27, 0.2]) if free == "e1" else jnp.array([0.1, 0.27])
    expect = _gauss_loglike(image, gaussian_image(e, 1.2, FLUX), sigma) + prior.log_prob(0.27)
    np.testing.assert_allclose(ld, expect, rtol=1e-13)


def test_sigma_map_and_mask(key):
    image, sigma = _image(key)
    smap = sigma * (1.0 + 0.1 * jnp.arange(100.0).reshape(10, 10) / 100)
    mask = jnp.ones((10, 10), bool).at[0, :].set(False).at[:, 3].set(False)
    e = jnp.array([0.1, 0.1])
    kw = dict(image=image, noise_sigma=smap, flux=FLUX, mask=mask)
    ld, _ = log_density(galaxy_model, (), kw, {"e": e})
    expect = _gauss_loglike(image, gaussian_image(e, 1.2, FLUX), smap, mask) - jnp.log(jnp.pi)
    np.testing.assert_allclose(ld, expect, rtol=1e-13)
    # A masked pixel does not matter, even if it is wild.
    ld2, _ = log_density(galaxy_model, (), {**kw, "image": image.at[0, 0].set(1e6)}, {"e": e})
    np.testing.assert_allclose(ld2, ld, rtol=1e-14)


def test_simulate_trace_substitute_condition(key):
    e = jnp.array([0.3, -0.2])
    sigma = 0.05
    model = handlers.substitute(galaxy_model, data={"e": e})
    tr = handlers.trace(handlers.seed(model, key)).get_trace(noise_sigma=sigma, flux=FLUX)
    assert tr["image"]["value"].shape == (10, 10)
    assert not tr["image"]["is_observed"]
    fn = tr["image"]["fn"]
    ref = gaussian_image(e, 1.2, FLUX)
    np.testing.assert_allclose(fn.base_dist.loc, ref, rtol=0, atol=1e-12 * float(ref.max()))
    # condition = observe
    cond = handlers.condition(galaxy_model, data={"image": tr["image"]["value"]})
    tr2 = handlers.trace(handlers.seed(cond, key)).get_trace(noise_sigma=sigma, flux=FLUX)
    assert tr2["image"]["is_observed"]


def test_simulated_noise_is_right(key):
    """Predictive draws: mean image = model, pixel variance = sigma^2 (in standard errors)."""
    e = jnp.array([0.1, 0.3])
    sigma, n = 0.1, 2000
    pred = Predictive(galaxy_model, posterior_samples={"e": jnp.tile(e, (n, 1))})
    img = pred(key, noise_sigma=sigma, flux=FLUX)["image"]
    assert img.shape == (n, 10, 10)
    resid = np.asarray(img - gaussian_image(e, 1.2, FLUX))
    assert np.max(np.abs(resid.mean(0))) < 5 * sigma / np.sqrt(n)
    z = (resid.var() - sigma**2) / (np.sqrt(2.0 / resid.size) * sigma**2)
    assert abs(z) < 5


def test_prior_predictive_draws_from_prior(key):
    n = 4000
    draws = Predictive(galaxy_model, num_samples=n)(key, noise_sigma=0.1, flux=FLUX, prior=EllipticityPrior(0.3))
    m2 = np.asarray(jnp.sum(draws["e"] ** 2, -1))
    assert abs(m2.mean() - float(EllipticityPrior(0.3).mean_sq_modulus)) < 4 * m2.std() / np.sqrt(n)


def test_plate_over_galaxies_sums_per_galaxy_terms(key):
    st = sims.noisy_stamps(key, sims.ring(4, 0.3), snr=15.0)
    sigma = float(st.noise_sigma)

    def many(images):
        with numpyro.plate("galaxies", images.shape[0]):
            galaxy_model(images, noise_sigma=sigma, flux=FLUX, prior=EllipticityPrior(0.3))

    e = jnp.array([[0.1, 0.0], [0.0, 0.2], [-0.3, 0.1], [0.2, 0.2]])
    ld, tr = log_density(many, (st.image,), {}, {"e": e})
    assert tr["e"]["value"].shape == (4, 2)
    single = sum(
        log_density(galaxy_model, (st.image[k],), dict(noise_sigma=sigma, flux=FLUX, prior=EllipticityPrior(0.3)), {"e": e[k]})[0]
        for k in range(4)
    )
    np.testing.assert_allclose(ld, single, rtol=1e-13)


def test_latent_nuisance_sites_and_peak_mode(key):
    image, sigma = _image(key)
    kw = dict(
        image=image, noise_sigma=sigma, size=dist.LogNormal(jnp.log(1.2), 0.2),
        flux=dist.Normal(FLUX, 2.0), centroid=dist.Normal(jnp.zeros(2), 0.5).to_event(1),
    )
    params = {"e": jnp.array([0.2, 0.1]), "size": 1.1, "flux": FLUX * 0.9, "centroid": jnp.array([0.1, -0.2])}
    ld, tr = log_density(galaxy_model, (), kw, params)
    assert {"e", "size", "flux", "centroid", "image"} <= set(tr)
    mean = gaussian_image(params["e"], 1.1, params["flux"], center=jnp.array([5.1, 4.8]))
    prior_terms = (
        -jnp.log(jnp.pi) + kw["size"].log_prob(1.1) + kw["flux"].log_prob(params["flux"])
        + kw["centroid"].log_prob(params["centroid"])
    )
    np.testing.assert_allclose(ld, _gauss_loglike(image, mean, sigma) + prior_terms, rtol=1e-13)
    # peak mode: flux follows e
    ld_p, _ = log_density(galaxy_model, (), dict(image=image, noise_sigma=sigma, peak=1.0), {"e": params["e"]})
    mean_p = gaussian_image(params["e"], 1.2, flux_from_peak(params["e"], 1.2, 1.0))
    np.testing.assert_allclose(ld_p, _gauss_loglike(image, mean_p, sigma) - jnp.log(jnp.pi), rtol=1e-13)


def test_nuts_recovers_truth_at_high_snr(key):
    """NUTS on the model: the posterior mean is within 5 posterior s.d. of the truth at S/N 50."""
    e_true = jnp.array([0.3, 0.0])
    image, sigma = _image(key, e=e_true, snr=50.0)
    mcmc = MCMC(NUTS(galaxy_model), num_warmup=300, num_samples=400, progress_bar=False)
    mcmc.run(jax.random.split(key)[1], image=image, noise_sigma=sigma, flux=FLUX, prior=EllipticityPrior(0.3))
    e = mcmc.get_samples()["e"]
    assert np.all(np.abs(e.mean(0) - e_true) < 5 * e.std(0))
    assert np.all(e.std(0) < 0.1)


def test_model_errors(key):
    image, sigma = _image(key)
    run = lambda **kw: log_density(galaxy_model, (), kw, {"e": jnp.zeros(2)})
    with pytest.raises(ShapesValueError, match="noise_sigma"):
        run(image=image, noise_sigma=0.0, flux=FLUX)
    with pytest.raises(ShapesValueError, match="exactly one of flux"):
        run(image=image, noise_sigma=sigma)
    with pytest.raises(ShapesValueError, match="exactly one of flux"):
        run(image=image, noise_sigma=sigma, flux=FLUX, peak=1.0)
    with pytest.raises(ShapesShapeError, match="image"):
        run(image=image[0], noise_sigma=sigma, flux=FLUX)
    with pytest.raises(ShapesValueError, match="NaN"):
        run(image=image.at[2, 2].set(jnp.nan), noise_sigma=sigma, flux=FLUX)
    with pytest.raises(ShapesShapeError, match="mask"):
        run(image=image, noise_sigma=sigma, flux=FLUX, mask=jnp.ones((9, 10), bool))
    with pytest.raises(ShapesShapeError, match="noise_sigma"):
        run(image=image, noise_sigma=jnp.ones((3, 3)), flux=FLUX)
    with pytest.raises(ShapesValueError, match="free"):
        run(image=image, noise_sigma=sigma, flux=FLUX, free="e3")
    with pytest.raises(ShapesValueError, match="event_shape"):
        run(image=image, noise_sigma=sigma, flux=FLUX, prior=EllipticityPrior1D(0.3))
    with pytest.raises(ShapesValueError, match="e_fixed"):
        log_density(galaxy_model, (), dict(image=image, noise_sigma=sigma, flux=FLUX, free="e1", e_fixed=(0.0, 1.0)), {"e1": 0.0})
    with pytest.raises(ShapesValueError, match="size"):
        run(image=image, noise_sigma=sigma, flux=FLUX, size=-1.0)


@pytest.mark.parametrize("over", [dict(flux=-1.0), dict(flux=0.0), dict(peak=-1.0), dict(peak=0.0)])
def test_non_positive_flux_or_peak_is_refused_by_the_model_and_the_fit(key, over):
    """A fixed flux or peak must be > 0: a typed error naming it, from the model and from
    ``fit_map`` (before anything is fitted), never a ``CONVERGED`` fit of a negative galaxy."""
    from numpyro_shapes import fit_map

    image, sigma = _image(key)
    (name,) = over
    with pytest.raises(ShapesValueError, match=f"{name} must be finite and > 0"):
        log_density(galaxy_model, (), dict(image=image, noise_sigma=sigma, **over), {"e": jnp.zeros(2)})
    with pytest.raises(ShapesValueError, match=f"{name} must be finite and > 0"):
        fit_map(galaxy_model, image[None], noise_sigma=sigma, method="fast", **over)


def test_render_mean_takes_every_form_of_quad_order():
    """``render_mean``'s quadrature order is one int, one per component (a list or tuple), or
    ``None`` (the renderer's default): each is a static setting of one compiled render, and
    the images are the single-galaxy renders'."""
    from numpyro_shapes.models import render_mean
    from numpyro_shapes.render import DEFAULT_QUAD_ORDER, gaussian_image

    e = jnp.array([[0.3, -0.1], [0.0, 0.4]])
    size, flux, cen = jnp.array([1.2, 1.5]), jnp.array([3.0, 2.0]), jnp.zeros((2, 2))
    ref = np.stack([gaussian_image(e[i], size[i], flux[i], shape=(8, 9), quad_order=DEFAULT_QUAD_ORDER) for i in range(2)])
    for q in (DEFAULT_QUAD_ORDER, np.int64(DEFAULT_QUAD_ORDER), None):
        np.testing.assert_allclose(render_mean(e, size, flux, cen, shape=(8, 9), quad_order=q), ref, rtol=1e-13, atol=1e-15)
    mix = ns_profiles.profile_mixture("exp")
    orders = [6] * len(mix.amplitudes)
    a = render_mean(e, size, flux, cen, shape=(8, 9), quad_order=orders, mixture=mix)
    b = render_mean(e, size, flux, cen, shape=(8, 9), quad_order=tuple(orders), mixture=mix)
    np.testing.assert_array_equal(a, b)
