"""Stamps as survey users hold them (issue 32): per-galaxy masks, weight maps with zeros, masked
arrays, ``galsim.Image``; the fit's S/N, Fisher information and covariance; LOW_INFORMATION.

Every comparison is against an exact reference: the same galaxy fitted alone, the stamp with
its bad pixels cut away, the model's log density evaluated directly, the S/N of a noiseless
stamp at its truth."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer.util import log_density

from numpyro_shapes import FitStatus, bias, fit_map, galaxy_model, render, sims
from numpyro_shapes.errors import ShapesShapeError, ShapesValueError
from numpyro_shapes.inputs import as_stamps
from numpyro_shapes.models import pixel_noise

E_REF = jnp.array([0.3, 0.0])
SNR = 20.0
KW = dict(peak=1.0, method="fast")  # one configuration: every fit below shares its compiled programs


@pytest.fixture(scope="module")
def stamps():
    st = sims.noisy_stamps(jax.random.PRNGKey(11), jnp.tile(E_REF, (4, 1)), snr=SNR)
    return np.asarray(st.image), float(st.noise_sigma)


def _fit(images, **kw):
    return fit_map(galaxy_model, images, **{**KW, **kw})


def test_a_stack_of_masks_beside_one_stamp_is_refused_not_summed(stamps):
    """The issue's case: mask=ones((2, 10, 10)) with one (10, 10) stamp summed its log density twice."""
    img, sig = stamps
    with pytest.raises(ShapesShapeError, match="mask of shape"):
        log_density(galaxy_model, (), dict(image=img[0], noise_sigma=sig, peak=1.0, mask=np.ones((2, 10, 10), bool)), {"e": E_REF})
    with pytest.raises(ShapesShapeError, match="noise_sigma of shape"):
        log_density(galaxy_model, (), dict(image=img[0], noise_sigma=np.full((2, 10, 10), sig), peak=1.0), {"e": E_REF})


def test_per_galaxy_masks_change_only_their_own_galaxy(stamps):
    """(n, ny, nx) masks: galaxy 1's log density is, bit for bit, that galaxy's alone with its
    mask; its fit does not depend on the other galaxies' masks; the unmasked galaxies' fits are
    unchanged."""
    img, sig = stamps
    masks = np.ones(img.shape, bool)
    masks[1, 2:5, 3:7] = False
    img = img.copy()
    img[1, 3, 4] = 1e6  # a cosmic ray under the mask
    st = as_stamps(img, noise_sigma=sig, mask=masks)
    for i in range(4):
        own = log_density(galaxy_model, (), dict(image=st.images[i], noise_sigma=st.noise_sigma[i], peak=1.0), {"e": E_REF})[0]
        alone = log_density(galaxy_model, (), dict(image=img[i], noise_sigma=sig, mask=masks[i], peak=1.0), {"e": E_REF})[0]
        assert float(own) == float(alone), i
    batch = _fit(img, noise_sigma=sig, mask=masks)
    # galaxy 1's fit does not depend on the other rows: every galaxy with galaxy 1's mask (the
    # same compiled program) gives galaxy 1 the same bits
    same = _fit(img, noise_sigma=sig, mask=np.broadcast_to(masks[1], img.shape))
    np.testing.assert_array_equal(batch.flat[1], same.flat[1])
    np.testing.assert_array_equal(batch.log_density[1], same.log_density[1])
    # and the unmasked galaxies are fitted as without any mask (another program: to rounding)
    plain = _fit(img, noise_sigma=sig)
    np.testing.assert_allclose(np.delete(np.asarray(batch.flat), 1, axis=0), np.delete(np.asarray(plain.flat), 1, axis=0),
                               rtol=0, atol=1e-12)
    assert not np.allclose(batch.flat[1], plain.flat[1], rtol=0, atol=1e-6)  # the mask (and the cosmic ray) mattered
    assert batch.status_names() == ["CONVERGED"] * 4
    assert np.all(np.isinf(np.asarray(batch.noise_sigma)[1][~masks[1]]))


def test_masked_array_and_weight_map_are_the_explicit_mask(stamps):
    """A numpy masked array, a weight map with zeros and the explicit mask give one fit, bit for
    bit; the masked pixels' values (NaN, 1e6) do not matter."""
    img, sig = stamps
    bad = np.zeros(img.shape, bool)
    bad[0, 4, 4] = bad[2, 0, :] = True
    dirty = img.copy()
    dirty[0, 4, 4], dirty[2, 0, :] = 1e6, np.nan
    ref = _fit(np.where(bad, 0.0, img), noise_sigma=sig, mask=~bad)
    via_ma = _fit(np.ma.array(dirty, mask=bad), noise_sigma=sig)
    weight = np.where(bad, 0.0, 1.0 / sig**2)
    via_w = _fit(dirty, weight=weight)
    via_sigma = _fit(dirty, noise_sigma=np.where(bad, np.inf, sig))
    for other in (via_ma, via_w, via_sigma):
        np.testing.assert_array_equal(other.flat, ref.flat)
        np.testing.assert_array_equal(other.log_density, ref.log_density)


def test_zero_weight_pixels_are_the_stamp_without_them(stamps):
    """A frame of zero-weight pixels (NaN values) around each stamp gives the fit, the log
    density and the first- and second-order bias terms of the stamp with the frame cut away."""
    img, sig = stamps
    framed = np.pad(img[:2], ((0, 0), (1, 1), (1, 1)), constant_values=np.nan)
    weight = np.zeros(framed.shape)
    weight[:, 1:-1, 1:-1] = 1.0 / sig**2
    a = _fit(img[:2], noise_sigma=sig)
    b = _fit(framed, weight=weight)
    np.testing.assert_allclose(b.flat, a.flat, rtol=0, atol=1e-13)
    np.testing.assert_allclose(b.log_density, a.log_density, rtol=1e-13)
    # order 2: its estimate holds every term (b1, prior, b2, b1[b1]); its noise is b1
    ca, cb = bias.correct(a, order=2), bias.correct(b, order=2)
    np.testing.assert_allclose(cb.noise, ca.noise, rtol=0, atol=1e-14)
    np.testing.assert_allclose(cb.estimate, ca.estimate, rtol=0, atol=1e-13)


def test_galsim_images_bring_their_pixel_scale():
    """A galsim.Image (or a list) is fitted with its array and pixel scale: a galaxy of
    half-size 0.24 arcsec on 0.2 arcsec pixels is the 1.2-pixel galaxy; other WCSs are refused."""
    galsim = pytest.importorskip("galsim")
    clean = np.asarray(render.gaussian_image(E_REF, 1.2, 10.0, shape=(10, 10)))
    im = galsim.Image(clean, scale=0.2)
    one = fit_map(galaxy_model, im, noise_sigma=0.1, flux=10.0, size=0.24, method="fast")
    two = fit_map(galaxy_model, [im, im], noise_sigma=0.1, flux=10.0, size=0.24, method="fast")
    assert one.spec.model_kwargs["pixel_scale"] == 0.2
    np.testing.assert_allclose(one.params["e"][0], E_REF, atol=1e-10)
    np.testing.assert_array_equal(two.flat[1], one.flat[0])
    with pytest.raises(ShapesValueError, match="not a simple pixel scale"):
        fit_map(galaxy_model, galsim.Image(clean, wcs=galsim.JacobianWCS(0.2, 0.01, 0.0, 0.2)), noise_sigma=0.1, flux=10.0)
    with pytest.raises(ShapesValueError, match="differs from the galsim.Image's pixel scale"):
        fit_map(galaxy_model, im, noise_sigma=0.1, flux=10.0, pixel_scale=1.0)
    with pytest.raises(ShapesValueError, match="share one pixel scale"):
        as_stamps([im, galsim.Image(clean, scale=0.3)], noise_sigma=0.1)


@pytest.mark.parametrize(
    "kw, err, match",
    [
        (dict(weight=-np.ones((10, 10))), ShapesValueError, "weight must be finite and >= 0"),
        (dict(weight=np.full((10, 10), np.nan)), ShapesValueError, "weight must be finite"),
        (dict(noise_sigma=1.0, weight=np.ones((10, 10))), ShapesValueError, "exactly one of noise_sigma"),
        ({}, ShapesValueError, "exactly one of noise_sigma"),
        (dict(noise_sigma=1.0, mask=np.ones((10, 10))), ShapesValueError, "mask must be boolean"),
        (dict(noise_sigma=1.0, mask=np.ones((3, 10, 10), bool)), ShapesShapeError, "mask of shape"),
        (dict(noise_sigma=-1.0), ShapesValueError, "noise_sigma must be > 0"),
        (dict(noise_sigma=np.nan), ShapesValueError, "noise_sigma must be > 0"),
    ],
)
def test_bad_masks_weights_and_noise_are_typed_errors(kw, err, match):
    with pytest.raises(err, match=match):
        as_stamps(np.zeros((2, 10, 10)), **kw)


def test_non_positive_flux_is_refused():
    with pytest.raises(ShapesValueError, match="flux"):
        render.gaussian_image(E_REF, 1.2, -1.0)
    for method in ("fast", "robust"):
        with pytest.raises(ShapesValueError, match="flux"):
            fit_map(galaxy_model, np.zeros((10, 10)), noise_sigma=1.0, flux=-1.0, method=method)


def test_s2n_fisher_and_covariance_at_a_noiseless_mode():
    """A noiseless stamp's MLE is its truth: there the fit's S/N is the paper's S/N, exactly, and
    (zero residuals) the Hessian is the Fisher information J^T W J, which is also what an
    independent forward-mode Jacobian of the renderer gives; e_cov is the Hessian's inverse."""
    sig = float(sims.noise_sigma_for_snr(SNR))
    clean = np.asarray(sims.noiseless_stamps(jnp.tile(E_REF, (2, 1))).image)
    f = _fit(clean, noise_sigma=sig)
    np.testing.assert_allclose(f.params["e"], np.tile(E_REF, (2, 1)), atol=1e-10)
    np.testing.assert_allclose(f.s2n, SNR, rtol=1e-10)
    np.testing.assert_allclose(f.fisher, f.hessian, rtol=1e-8, atol=1e-10 * float(np.max(f.hessian)))
    jac = jax.jacfwd(lambda e: render.gaussian_image(e, 1.2, render.flux_from_peak(e, 1.2, 1.0), quad_order=12).ravel())(E_REF)
    np.testing.assert_allclose(f.fisher[0], jac.T @ jac / sig**2, rtol=1e-6, atol=1e-10 * float(np.max(f.fisher[0])))
    np.testing.assert_allclose(f.e_cov()[0], np.linalg.inv(np.asarray(f.hessian[0])), rtol=1e-12)
    ds = f.to_dataset()
    for name in ("e1", "e2", "e_cov", "flags", "s2n"):
        assert name in ds
    np.testing.assert_array_equal(ds["e1"].values, np.asarray(f.params["e"])[:, 0])


def test_a_stamp_without_information_about_e_is_flagged(stamps):
    """Every pixel masked, or only a far corner left: the mode is the prior's (here a flat one:
    no strict maximum either), not a measurement, so LOW_INFORMATION, never CONVERGED; the
    well-measured galaxies stay CONVERGED."""
    img, sig = stamps
    masks = np.ones(img.shape, bool)
    masks[1] = False  # nothing left
    masks[2] = False
    masks[2, :2, :2] = True  # a 2 x 2 corner, far from the galaxy
    f = _fit(img, noise_sigma=sig, mask=masks)
    assert f.status_names() == ["CONVERGED", "LOW_INFORMATION", "LOW_INFORMATION", "CONVERGED"]
    assert float(f.s2n[1]) == 0.0 and float(f.s2n[2]) < 0.5
    assert int(FitStatus.LOW_INFORMATION) not in np.asarray(f.status)[[0, 3]]


def test_model_kwargs_keep_the_models_keywords_apart(stamps):
    """A model keyword that is also a fitter option goes in model_kwargs=; a name in both places is refused."""
    img, sig = stamps
    a = fit_map(galaxy_model, img[:1], noise_sigma=sig, method="fast", model_kwargs=dict(peak=1.0))
    b = _fit(img[:1], noise_sigma=sig)
    np.testing.assert_array_equal(a.flat, b.flat)
    with pytest.raises(ShapesValueError, match="both in model_kwargs"):
        fit_map(galaxy_model, img[:1], noise_sigma=sig, peak=1.0, model_kwargs=dict(peak=1.0))


def test_pixel_noise_is_the_masked_gaussian():
    """pixel_noise: inf noise is a pixel left out, equal to the explicit mask; finite everywhere it is the plain Normal."""
    mean, data = jnp.arange(6.0).reshape(2, 3), jnp.ones((2, 3))
    sig = jnp.array([[1.0, jnp.inf, 2.0], [0.5, 1.0, jnp.inf]])
    counts = np.isfinite(np.asarray(sig))
    got = pixel_noise(mean, sig).log_prob(data)
    r = np.asarray(data - mean)
    s = np.where(counts, np.asarray(sig), 1.0)
    want = np.sum(np.where(counts, -0.5 * (r / s) ** 2 - np.log(np.sqrt(2 * np.pi) * s), 0.0))
    np.testing.assert_allclose(got, want, rtol=1e-14)
    plain = pixel_noise(mean, 2.0)
    assert type(plain.base_dist).__name__ == "Normal"


def test_bring_your_own_model_example_runs():
    """The example at tiny size: a user's model (sky, size prior) with per-galaxy masks is fitted,
    corrected and sampled; the fit is the mode of the user's model (vanishing Newton decrement of
    NumPyro's own log density there) and the masked column did not count."""
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[1] / "examples" / "bring_your_own_model.py"
    spec = importlib.util.spec_from_file_location("bring_your_own_model", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = mod.main(n=2, n_posterior=1)
    fit = out["fit"]
    assert fit.status_names() == ["CONVERGED"] * 2
    assert set(fit.spec.names) == {"e", "size", "sky"}
    assert np.all(np.isinf(np.asarray(fit.noise_sigma)[~out["mask"]]))
    assert np.all(np.isfinite(np.asarray(out["corrected"].estimate)))
    assert "posterior" in out["posterior"]


# --------------------------------------------------------------------------------------
# the plugin contract: the caller names the data, the noise and the observed site
# --------------------------------------------------------------------------------------


def _paper_galaxy(data, sigma, peak, method):
    """The paper's galaxy written by hand (``method`` is a keyword of the model's own that
    collides with a fit_map option; it picks nothing here but must reach the model)."""
    import numpyro

    from numpyro_shapes import UniformDisk

    assert method == "mine"
    e = numpyro.sample("e", UniformDisk())
    mean = render.gaussian_image(e, 1.2, render.flux_from_peak(e, 1.2, peak), shape=(10, 10), quad_order=8, positive_flux=False)
    return mean


def users_galaxy(y=None, *, sigma, peak=1.0, method="mine"):
    import numpyro

    numpyro.sample("y", pixel_noise(_paper_galaxy(y, sigma, peak, method), sigma), obs=y)


def canonical_galaxy(image=None, *, noise_sigma, peak=1.0, method="mine"):
    import numpyro

    numpyro.sample("image", pixel_noise(_paper_galaxy(image, noise_sigma, peak, method), noise_sigma), obs=image)


def test_a_model_with_its_own_names_is_fitted_corrected_and_sampled(stamps):
    """data_arg/noise_arg/obs_site: a model whose data is ``y``, noise ``sigma`` and observed site
    ``"y"`` (and with a keyword ``method`` of its own, through model_kwargs=) gives, bit for bit,
    the fit and the correction of the same model written with the package's names, with a mask;
    posterior.sample takes the same names."""
    from numpyro_shapes import posterior

    img, sig = stamps
    mask = np.ones(img.shape[1:], bool)
    mask[0] = False
    names = dict(data_arg="y", noise_arg="sigma", obs_site="y")
    mine = fit_map(users_galaxy, img[:2], noise_sigma=sig, mask=mask, method="fast", model_kwargs={"method": "mine"}, **names)
    ref = fit_map(canonical_galaxy, img[:2], noise_sigma=sig, mask=mask, method="fast", model_kwargs={"method": "mine"})
    np.testing.assert_array_equal(mine.flat, ref.flat)
    np.testing.assert_array_equal(mine.hessian, ref.hessian)
    assert mine.status_names() == ["CONVERGED"] * 2
    cor = bias.correct(mine)
    np.testing.assert_array_equal(cor.estimate, bias.correct(ref).estimate)
    # noise_bias keeps the model's keywords apart too (``method`` is also one of its options)
    direct = bias.noise_bias(users_galaxy, {"e": mine.params["e"][0]}, obs_site="y",
                             model_kwargs={"method": "mine", "sigma": mine.noise_sigma[0]})
    np.testing.assert_allclose(direct.first_order, cor.noise[0], rtol=1e-10, atol=1e-14)
    post = posterior.sample(users_galaxy, img[:1], noise_sigma=sig, mask=mask, method="laplace-is", num_draws=64,
                            model_kwargs={"method": "mine"}, **names)
    assert np.asarray(post["posterior"]["e"]).shape[-1] == 2


def test_contract_names_are_checked():
    import numpyro

    def clash(y=None, *, noise_sigma):
        numpyro.sample("image", pixel_noise(jnp.zeros((10, 10)), 1.0))  # a latent site named like the package's observation
        numpyro.sample("y", pixel_noise(jnp.zeros((10, 10)), noise_sigma), obs=y)

    with pytest.raises(ShapesValueError, match="has a site named 'image' besides its observed site 'y'"):
        fit_map(clash, np.zeros((10, 10)), noise_sigma=1.0, data_arg="y", obs_site="y")
    with pytest.raises(ShapesValueError, match="data_arg must be a Python identifier"):
        fit_map(galaxy_model, np.zeros((10, 10)), noise_sigma=1.0, data_arg="not a name")
    with pytest.raises(ShapesValueError, match="noise_arg=None"):
        fit_map(galaxy_model, np.zeros((10, 10)), noise_sigma=1.0, noise_arg=None)


def test_noise_bias_results_vmap():
    """BiasTerms carries its parameter names as static pytree data: vmap over noise_bias gives
    every galaxy's terms, equal to the one-galaxy call."""
    es = jnp.array([[0.1, 0.0], [0.3, 0.1]])
    terms = jax.vmap(lambda e: bias.noise_bias(galaxy_model, {"e": e}, noise_sigma=0.1, peak=1.0))(es)
    one = bias.noise_bias(galaxy_model, {"e": es[1]}, noise_sigma=0.1, peak=1.0)
    assert terms.first_order.shape == (2, 2) and tuple(terms.names) == ("e[0]", "e[1]") == tuple(one.names)
    np.testing.assert_allclose(terms.first_order[1], one.first_order, rtol=1e-12, atol=1e-15)


def test_the_readmes_whole_path_runs(capsys):
    """The README's first code block (stamps -> fit_map -> corrected e with covariance -> shear
    with m) runs as printed, and its m is consistent with zero at its own error."""
    import pathlib
    import re

    readme = (pathlib.Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = readme.split("## The whole path", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    out = capsys.readouterr().out
    assert "m = " in out and "CONVERGED" in out
    m, err = float(scope["bias"].m[0, 0]), float(scope["bias"].m_err[0, 0])
    assert np.isfinite(err) and err > 0 and abs(m) < 4 * err


# a long statistical run: the MAP case (its prior terms) is in -m slow, the MLE case in the default run
@pytest.mark.parametrize("prior", [None, pytest.param(0.3, marks=pytest.mark.slow)], ids=["mle", "map"])
def test_corrected_covariance_is_the_scatter_of_corrected_estimates(prior):
    """Corrected.cov = F^{-1} (docs/derivations.md): over 1024 noise realisations of one galaxy
    at S/N 20, the sample variance of each corrected component equals the mean F^{-1} within
    4 standard errors of the sample variance (se = s^2 sqrt(2 / (n - 1)))."""
    from numpyro_shapes import EllipticityPrior

    n = 1024
    st = sims.noisy_stamps(jax.random.PRNGKey(31), jnp.tile(E_REF, (n, 1)), snr=SNR)
    kw = {} if prior is None else dict(prior=EllipticityPrior(prior))
    cor = bias.correct(_fit(st.image, noise_sigma=st.noise_sigma, **kw))
    ok = np.asarray(cor.valid)
    assert ok.sum() >= n - 2
    est, cov = np.asarray(cor.estimate)[ok], np.asarray(cor.cov)[ok]
    s2 = est.var(axis=0, ddof=1)
    se = s2 * np.sqrt(2.0 / (ok.sum() - 1))
    z = (s2 - np.diagonal(cov, axis1=1, axis2=2).mean(0)) / se
    assert np.all(np.abs(z) < 4.0), z


def test_the_joint_hierarchical_model_leaves_zero_weight_pixels_out(stamps):
    """hierarchical.joint_model (the one-stage shear posterior) takes noise maps with inf like
    galaxy_model: a zero-weight pixel's value does not change its log density, which equals the
    one with that pixel masked explicitly."""
    from numpyro_shapes.hierarchical import joint_model

    img, sig = stamps
    sigma = np.full(img.shape, sig)
    sigma[1, 2, 3] = np.inf
    mask = np.isfinite(sigma)
    params = {"g": jnp.array([0.01, -0.02]), "e_s": jnp.tile(E_REF, (4, 1))}

    def lp(image, **kw):
        return float(log_density(joint_model, (image,), dict(peak=1.0, **kw), params)[0])

    hit = img.copy()
    hit[1, 2, 3] += 1e3
    a = lp(img, noise_sigma=sigma)
    assert a == lp(hit, noise_sigma=sigma)
    np.testing.assert_allclose(a, lp(img, noise_sigma=sig, mask=mask), rtol=1e-13)
    assert a != lp(img, noise_sigma=sig)  # the pixel counts without its zero weight
