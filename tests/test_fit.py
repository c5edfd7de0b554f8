"""MAP/MLE fitting: the mode in the model's own parameters, global modes, flags, batches."""

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import pytest
from numpyro.infer import SVI, Trace_ELBO
from numpyro.infer.autoguide import AutoLaplaceApproximation
from numpyro.infer.util import log_density
from numpyro.optim import Minimize

from numpyro_shapes import EllipticityPrior, EllipticityPrior1D, galaxy_model, sims
from numpyro_shapes.errors import ShapesPrecisionError, ShapesShapeError, ShapesValueError
from numpyro_shapes.fit import MIN_CHUNK, FitStatus, adaptive_moments, auto_batch_size, fit_map, image_moments, moments_ellipticity
from numpyro_shapes.render import flux_from_peak, gaussian_image

E_REF = jnp.array([0.3, 0.0])
FLUX = float(flux_from_peak(E_REF, 1.2))


def _toy(image=None, noise_sigma=1.0):
    """x ~ LogNormal(0, 1/2): mode exp(-1/4) in x; the log-space (unconstrained) mode is 1."""
    numpyro.sample("x", dist.LogNormal(0.0, 0.5))
    numpyro.sample("image", dist.Normal(0.0, noise_sigma).expand(jnp.shape(image)).to_event(2), obs=image)


def test_mode_is_in_model_parameters_not_unconstrained_space():
    img = jnp.zeros((3, 3))
    res = fit_map(_toy, img, noise_sigma=1.0)
    assert res.status_names() == ["CONVERGED"]
    np.testing.assert_allclose(res.params["x"][0], np.exp(-0.25), rtol=0, atol=1e-8)
    # NumPyro's Laplace approximation finds the mode of the unconstrained density: x = 1.
    guide = AutoLaplaceApproximation(_toy)
    svi = SVI(_toy, guide, Minimize(), Trace_ELBO())
    state = svi.init(jax.random.PRNGKey(0), image=img, noise_sigma=1.0)
    state, _ = svi.update(state, image=img, noise_sigma=1.0)
    x_unc = guide.median(svi.get_params(state))["x"]
    np.testing.assert_allclose(x_unc, 1.0, atol=1e-4)
    assert abs(x_unc - res.params["x"][0]) > 0.2
    # Laplace covariance in x: -d2/dx2 log p at the mode = (1 + 1/s^2 ... ) checked by autodiff
    lp = lambda x: dist.LogNormal(0.0, 0.5).log_prob(x)
    np.testing.assert_allclose(res.hessian[0, 0, 0], -jax.hessian(lp)(np.exp(-0.25)), rtol=1e-10)


def _grid_mode_2d(logp, n_coarse=0.05, levels=12, half=5, shrink=4.0):
    """Brute force: coarse grid over the disk, then zoomed grids around the best point."""
    h = n_coarse
    g = np.arange(-1 + h / 2, 1, h)
    e1, e2 = np.meshgrid(g, g, indexing="ij")
    pts = np.stack([e1.ravel(), e2.ravel()], -1)
    pts = pts[np.sum(pts**2, -1) < 0.98**2]
    vals = logp(jnp.asarray(pts))
    best = pts[int(jnp.nanargmax(vals))]
    k = np.arange(-half, half + 1)
    for _ in range(levels):
        h /= shrink
        d1, d2 = np.meshgrid(k * h, k * h, indexing="ij")
        cand = best + np.stack([d1.ravel(), d2.ravel()], -1)
        best = cand[int(jnp.nanargmax(logp(jnp.asarray(cand))))]
    return best, h


def _batched_grid_modes(images, sigma, **kw):
    def logp_one(img):
        def f(e):
            return log_density(galaxy_model, (), dict(image=img, noise_sigma=sigma, flux=FLUX, **kw), {"e": e})[0]

        return jax.vmap(f)

    fns = [jax.jit(logp_one(img)) for img in images]
    return np.array([_grid_mode_2d(f)[0] for f in fns])


@pytest.fixture(scope="module")
def nu10_stamps():
    return sims.noisy_stamps(jax.random.PRNGKey(10), jnp.tile(E_REF, (200, 1)), snr=10.0)


@pytest.mark.parametrize("prior", [pytest.param(EllipticityPrior(0.3), id="MAP"),
                                   pytest.param(None, id="MLE", marks=pytest.mark.slow)])  # MLE: in -m slow
def test_global_mode_matches_brute_force_grid(nu10_stamps, prior):
    n = 128 if prior is not None else 100  # both fit in one chunk of 128 (shared with the nu = 20 test)
    images, sigma = nu10_stamps.image[:n], float(nu10_stamps.noise_sigma)
    res = fit_map(galaxy_model, images, noise_sigma=sigma, flux=FLUX, prior=prior)
    counts = res.status_counts()
    # A MAP always has an interior mode (the prior vanishes at |e| = 1). A few ML stamps at
    # nu = 10 have none (the likelihood keeps rising towards a needle, |e| -> 1): they must be
    # flagged ON_BOUNDARY, never reported converged, and nothing else may fail.
    assert counts["CONVERGED"] + counts["ON_BOUNDARY"] == n, counts
    if prior is not None:
        assert counts["ON_BOUNDARY"] == 0
    assert counts["ON_BOUNDARY"] <= 0.1 * n
    # Brute force on a vectorised grid of the same log density, all stamps at once.
    def logp(img, e):
        return log_density(galaxy_model, (), dict(image=img, noise_sigma=sigma, flux=FLUX, prior=prior), {"e": e})[0]

    # The grid's time is running, not compiling: XLA's default optimisation level (3) for it,
    # not the test run's 0; the per-stamp densities as one program, not op by op.
    level3 = {"xla_backend_optimization_level": 3}
    grid_f = jax.jit(jax.vmap(jax.vmap(logp, in_axes=(None, 0)), in_axes=(0, None)), compiler_options=level3)
    grid_b = jax.jit(jax.vmap(jax.vmap(logp, in_axes=(None, 0)), in_axes=(0, 0)), compiler_options=level3)
    logp_b = jax.jit(jax.vmap(logp))
    h = 0.05
    g = np.arange(-1 + h / 2, 1, h)
    pts = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    pts = pts[np.sum(pts**2, -1) < 0.98**2]
    vals = np.nan_to_num(np.asarray(grid_f(images, jnp.asarray(pts))), nan=-np.inf)
    # Zoom in from two coarse starts per stamp (modes can be close in density): the best coarse
    # point and the best one at least 0.2 away from it (another basin, if there is one); keep
    # the better end point. Shrinking by 5 over 9 levels ends at a spacing of 2.6e-8.
    top = 2
    first = np.argmax(vals, axis=1)
    far = np.linalg.norm(pts[None, :, :] - pts[first][:, None, :], axis=-1) > 0.2
    second = np.argmax(np.where(far, vals, -np.inf), axis=1)
    best = np.stack([pts[first], pts[second]], axis=1).reshape(n * top, 2)
    imgs = jnp.repeat(images, top, axis=0)
    k = np.arange(-5, 6)
    for _ in range(9):
        h /= 5.0
        off = np.stack(np.meshgrid(k * h, k * h, indexing="ij"), -1).reshape(-1, 2)
        cand = best[:, None, :] + off[None]
        v = np.asarray(grid_b(imgs, jnp.asarray(cand)))
        best = cand[np.arange(n * top), np.nanargmax(v, axis=1)]
    lp_end = np.asarray(logp_b(imgs, jnp.asarray(best))).reshape(n, top)
    best = best.reshape(n, top, 2)[np.arange(n), np.nanargmax(lp_end, axis=1)]
    ok = np.asarray(res.converged)
    err = np.max(np.abs(np.asarray(res.params["e"]) - best), axis=1)[ok]
    assert np.max(err) < 1e-6, f"worst |e_fit - e_grid| = {np.max(err):.3g}"
    # Every fit (boundary ones included) is at least as probable as the grid's best point.
    lp_grid = np.asarray(logp_b(images, jnp.asarray(best)))
    assert np.all(np.asarray(res.log_density) >= lp_grid - 1e-9)
    edge = ~ok
    assert np.all(np.linalg.norm(np.asarray(res.params["e"])[edge], axis=1) > 0.99)


def test_one_component_fit_matches_grid(key):
    st = sims.noisy_stamps(key, jnp.tile(E_REF, (40, 1)), snr=10.0)
    sigma = float(st.noise_sigma)
    prior = EllipticityPrior1D(0.3)
    res = fit_map(galaxy_model, st.image, noise_sigma=sigma, flux=FLUX, prior=prior, free="e1")
    assert np.all(res.converged)
    assert res.ellipticity().shape == (40, 2)
    np.testing.assert_array_equal(res.ellipticity()[:, 1], 0.0)

    def logp(img, x):
        return log_density(galaxy_model, (), dict(image=img, noise_sigma=sigma, flux=FLUX, prior=prior, free="e1"), {"e1": x})[0]

    vv = jax.jit(jax.vmap(jax.vmap(logp, in_axes=(None, 0)), in_axes=(0, 0)), compiler_options={"xla_backend_optimization_level": 3})
    grid = np.linspace(-0.99, 0.99, 1999)
    best = grid[np.argmax(np.asarray(vv(st.image, jnp.tile(grid, (40, 1)))), axis=1)]
    h = grid[1] - grid[0]
    for _ in range(12):
        h /= 4.0
        cand = best[:, None] + h * np.arange(-5, 6)[None]
        best = cand[np.arange(40), np.argmax(np.asarray(vv(st.image, jnp.asarray(cand))), axis=1)]
    assert np.max(np.abs(np.asarray(res.params["e1"]) - best)) < 1e-6


@pytest.mark.parametrize("nu, n, prior", [
    pytest.param(10.0, 200, None, id="nu10-mle", marks=pytest.mark.slow),  # the long statistical runs: -m slow
    pytest.param(10.0, 200, EllipticityPrior(0.3), id="nu10-map", marks=pytest.mark.slow),
    pytest.param(20.0, 100, None, id="nu20-mle", marks=pytest.mark.slow),  # nu20-map keeps the robust/fast match in the default run
    pytest.param(20.0, 100, EllipticityPrior(0.3), id="nu20-map"),
])
def test_no_failures_at_nu10_and_nu20(nu, n, prior):
    """Paper setup, MLE and MAP: none of 200 (nu=10) or 100 (nu=20) stamps fails. At nu = 10
    the production path (``method="fast"`` with its robust fallback; the robust path alone is
    checked at nu = 10 by the brute-force grid test), at nu = 20 the robust path, which the
    fast path must then match. One S/N and estimator per test, so pytest-xdist spreads them."""
    st = sims.noisy_stamps(jax.random.PRNGKey(int(nu)), jnp.tile(E_REF, (n, 1)), snr=nu)
    method = "fast" if nu < 20 else "robust"
    # the robust fits at nu = 20 run in chunks of 128, as the grid test's do: one compilation
    # (the run's persistent cache) serves both
    res = fit_map(galaxy_model, st.image, noise_sigma=st.noise_sigma, flux=FLUX, prior=prior, batch_size=100 if method == "fast" else 128, method=method)
    counts = res.status_counts()
    failed = counts["MAX_ITERATIONS"] + counts["NOT_A_MAXIMUM"] + counts["NON_FINITE"]
    assert failed == 0, counts
    if prior is not None or nu >= 20:
        assert counts["CONVERGED"] == n, counts
    if nu >= 20:
        _assert_fast_path_matches(res, st.image, st.noise_sigma, flux=FLUX, prior=prior, batch_size=100)


def _assert_fast_path_matches(robust, images, noise_sigma, atol=1e-8, **kw):
    """method="fast" without its fallback converges on (almost) every stamp, at the robust
    path's mode (to atol), density and Hessian, with the decrement under tolerance."""
    fast = fit_map(galaxy_model, images, noise_sigma=noise_sigma, method="fast", fallback=False, **kw)
    n = robust.flat.shape[0]
    both = np.asarray(fast.converged & robust.converged)
    assert both.sum() >= n - max(1, n // 50), fast.status_counts()
    np.testing.assert_allclose(np.asarray(fast.flat)[both], np.asarray(robust.flat)[both], atol=atol)
    np.testing.assert_allclose(np.asarray(fast.log_density)[both], np.asarray(robust.log_density)[both], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(fast.hessian)[both], np.asarray(robust.hessian)[both], rtol=1e-6)
    assert np.all(np.asarray(fast.decrement)[np.asarray(fast.converged)] < 1e-16)


@pytest.mark.slow
@pytest.mark.parametrize("prior", [None, EllipticityPrior(0.3)], ids=["MLE", "MAP"])
def test_failure_rate_below_one_in_a_thousand_at_nu10(prior):
    """10^4 paper stamps at S/N 10 through the production path (fast, robust fallback)."""
    n = 10000
    st = sims.noisy_stamps(jax.random.PRNGKey(99), jnp.tile(E_REF, (n, 1)), snr=10.0)
    res = fit_map(galaxy_model, st.image, noise_sigma=st.noise_sigma, flux=FLUX, prior=prior, method="fast")
    c = res.status_counts()
    assert c["MAX_ITERATIONS"] + c["NOT_A_MAXIMUM"] + c["NON_FINITE"] < n / 1000, c
    if prior is not None:
        assert c["ON_BOUNDARY"] == 0, c


@pytest.mark.slow  # a long statistical run: in `-m slow`, out of the default run
def test_six_parameter_fit_pulls_have_unit_variance(key):
    """e + size + flux + centroid free at S/N 40: truth recovered, Laplace errors honest."""
    n = 100
    st = sims.noisy_stamps(key, jnp.tile(jnp.array([0.2, -0.1]), (n, 1)), snr=40.0, centroid=jnp.array([0.2, -0.3]))
    kw = dict(
        prior=EllipticityPrior(0.3),
        size=dist.LogNormal(jnp.log(1.2), 0.5),
        flux=dist.Normal(FLUX, 10 * FLUX),
        centroid=dist.Normal(jnp.zeros(2), 2.0).to_event(1),
    )
    res = fit_map(galaxy_model, st.image, noise_sigma=st.noise_sigma, n_starts=1, **kw)
    assert res.status_counts()["CONVERGED"] == n
    assert res.spec.flat_names == ("centroid[0]", "centroid[1]", "e[0]", "e[1]", "flux", "size")
    truth = np.array([0.2, -0.3, 0.2, -0.1, float(st.flux[0]), 1.2])
    cov = np.linalg.inv(np.asarray(res.hessian))
    sd = np.sqrt(np.einsum("nii->ni", cov))
    pulls = (np.asarray(res.flat) - truth) / sd
    assert np.all(np.abs(pulls.mean(0)) < 4 / np.sqrt(n)), pulls.mean(0)
    assert np.all(np.abs(pulls.var(0) - 1) < 4 * np.sqrt(2 / n)), pulls.var(0)
    _assert_fast_path_matches(res, st.image, st.noise_sigma, atol=1e-7, **kw)


def test_failing_galaxy_is_flagged_not_propagated(key):
    st = sims.noisy_stamps(key, jnp.tile(E_REF, (6, 1)), snr=15.0)
    good = fit_map(galaxy_model, st.image, noise_sigma=st.noise_sigma, flux=FLUX, prior=EllipticityPrior(0.3), n_starts=1)
    bad_img = st.image.at[2, 4, 4].set(jnp.nan)
    with pytest.raises(ShapesValueError, match="NaN"):
        fit_map(galaxy_model, bad_img, noise_sigma=st.noise_sigma, flux=FLUX, prior=EllipticityPrior(0.3))
    bad = fit_map(galaxy_model, bad_img, noise_sigma=st.noise_sigma, flux=FLUX, prior=EllipticityPrior(0.3), nan_policy="flag", n_starts=1)
    assert bad.status_names()[2] == "NON_FINITE"
    others = np.array([0, 1, 3, 4, 5])
    assert np.all(np.asarray(bad.status)[others] == FitStatus.CONVERGED)
    np.testing.assert_allclose(bad.flat[others], good.flat[others], atol=1e-12)


def test_boundary_mode_is_flagged():
    """A noise-free infinitely thin line: the 1-D MLE runs to e1 -> 1 and is flagged."""
    x_strip = gaussian_image(jnp.array([0.999999, 0.0]), 1.2, FLUX)
    res = fit_map(galaxy_model, x_strip, noise_sigma=1e-3, flux=FLUX, free="e1")
    assert res.status_names() == ["ON_BOUNDARY"]
    assert res.params["e1"][0] > 0.999


def test_single_stamp_per_galaxy_noise_and_dataset(key):
    st = sims.noisy_stamps(key, sims.ring(4, 0.3), snr=30.0)
    # the MAP settings of the flagging tests below: the same compiled chunk (the run's cache)
    kw = dict(flux=FLUX, prior=EllipticityPrior(0.3), n_starts=1)
    one = fit_map(galaxy_model, st.image[0], noise_sigma=st.noise_sigma, **kw)
    assert one.flat.shape == (1, 2) and one.hessian.shape == (1, 2, 2)
    sig = jnp.full(4, st.noise_sigma)
    many = fit_map(galaxy_model, st.image, noise_sigma=sig, **kw)
    np.testing.assert_allclose(many.flat[0], one.flat[0], atol=1e-10)
    ds = many.to_dataset()
    assert ds["estimate"].dims == ("galaxy", "param") and list(ds["param"].values) == ["e[0]", "e[1]"]
    assert ds["status"].attrs["flag_meanings"].split()[0] == "CONVERGED"
    # batch_size smaller than the batch gives the same answer
    chunked = fit_map(galaxy_model, st.image, noise_sigma=sig, batch_size=3, **kw)
    np.testing.assert_allclose(chunked.flat, many.flat, atol=1e-12)


def test_moments_start_is_close_at_high_snr():
    img = gaussian_image(jnp.array([0.3, 0.2]), 2.0, 100.0, shape=(24, 24))
    e = moments_ellipticity(img)
    np.testing.assert_allclose(e, [0.3, 0.2], atol=0.02)


@pytest.mark.parametrize("e, r", [((0.3, 0.2), 2.0), ((-0.5, 0.1), 3.0), ((0.3, 0.1), 1.2)])
def test_adaptive_moments_recover_a_gaussian(e, r):
    """Noise-free pixel-integrated Gaussians, centre off the pixel grid: the weighted-moment
    fixed point M = C returns e, r, the flux and the centroid (to the pixel-window approximation
    C_obs = C + 1/12, good to a few 1e-3 in e at r = 1.2)."""
    n = 24 if r > 1.5 else 10
    img = gaussian_image(jnp.array(e), r, 3.0, shape=(n, n), center=jnp.array([0.5 * n + 0.3, 0.5 * n - 0.2]))
    m = adaptive_moments(img)
    tol = 0.03 if r < 1.5 else 0.01
    np.testing.assert_allclose(m.e, e, atol=tol)
    np.testing.assert_allclose([m.size, m.flux], [r, 3.0], rtol=tol)
    np.testing.assert_allclose(m.centroid, [0.3, -0.2], atol=tol)


def test_continuation_finishes_the_rows_the_full_pass_leaves(monkeypatch):
    """nu=10 MLE: the rows the full pass leaves at MAX_ITERATIONS are fitted on once from their
    last iterate (twice the iterations, CONTINUE_EXACT of them exact) before anything goes to the
    robust fallback. They come back converged, at the modes a long fast fit reaches, with
    n_iter = 2 x iterations; every other row is untouched; and the pass is the screen's second
    fits' compiled program (its settings differ only in the plan, an argument)."""
    from numpyro_shapes.fit import api
    from numpyro_shapes.fit.fast import FastSettings, split_plan

    n = 64
    st = sims.noisy_stamps(jax.random.PRNGKey(11), jnp.tile(E_REF, (n, 1)), snr=10.0)
    kw = dict(noise_sigma=st.noise_sigma, peak=1.0, method="fast", fallback=False, screen_gap=None, quick=None)
    cont = fit_map(galaxy_model, st.image, **kw)
    longer = fit_map(galaxy_model, st.image, iterations=60, exact_steps=40, **kw)
    with monkeypatch.context() as m:
        m.setattr(api, "_continue_unfinished", lambda out, rows, *a, **k: (out, rows))
        cut = fit_map(galaxy_model, st.image, **kw)
    left = np.flatnonzero(np.asarray(cut.status) == FitStatus.MAX_ITERATIONS)
    assert left.size >= 3, cut.status_counts()
    done = left[np.asarray(cont.converged)[left]]
    assert done.size >= 0.8 * left.size, (left.size, done.size)
    assert np.all(np.asarray(cont.n_iter)[left] == 16) and np.all(np.asarray(cut.n_iter)[left] == 8)
    np.testing.assert_allclose(np.asarray(cont.flat)[done], np.asarray(longer.flat)[done], atol=1e-7)
    assert np.all(np.asarray(longer.converged)[done])
    rest = np.setdiff1d(np.arange(n), left)
    np.testing.assert_array_equal(np.asarray(cont.flat)[rest], np.asarray(cut.flat)[rest])
    fast = FastSettings(key=jax.random.PRNGKey(0), iterations=8, tol=1e-16, boundary=1e-3, exact_steps=3)
    a, b = split_plan(api._continue_settings(fast)), split_plan(api._rival_settings(fast))
    assert a[:2] == b[:2] and int(a[2].exact_steps) == api.CONTINUE_EXACT != int(b[2].exact_steps)


def test_adaptive_moments_suppress_the_noise_of_small_stamps():
    """Paper stamps at S/N 20: the unweighted moments' size is dominated by the noise of the
    whole stamp; the weighted one is within a few percent of r (mean over 400 stamps, its
    standard error included), and a blank stamp gives finite values at the stamp centre."""
    st = sims.noisy_stamps(jax.random.PRNGKey(5), jnp.tile(E_REF, (400, 1)), snr=20.0)
    w = jax.vmap(adaptive_moments)(st.image)
    u = jax.vmap(image_moments)(st.image)
    size, se = float(jnp.mean(w.size)), float(jnp.std(w.size) / 20.0)
    assert abs(size - 1.2) < 0.05 * 1.2 + 3 * se, size
    assert float(jnp.mean(u.size)) > 1.5 * 1.2
    assert float(jnp.mean(jnp.abs(w.e[:, 0] - 0.3))) < float(jnp.mean(jnp.abs(u.e[:, 0] - 0.3)))
    blank = adaptive_moments(jnp.zeros((10, 10)))
    assert all(np.all(np.isfinite(np.asarray(v))) for v in blank)
    np.testing.assert_array_equal(blank.centroid, [0.0, 0.0])


def test_quick_pass_refits_what_it_leaves_unconverged(no_continuation):
    """quick=(4, 2) leaves some nu=10 MAP stamps unconverged; exactly those are refitted with the
    full schedule (n_iter = 8) and equal the single-pass fit there, and the rest are converged by
    the same test (lambda^2 < tol) and agree with the single pass to that tolerance. (Without
    the continuation pass, which fits on whatever the full schedule leaves.)"""
    from numpyro_shapes import fit as fit_mod

    n = 64
    st = sims.noisy_stamps(jax.random.PRNGKey(3), jnp.tile(E_REF, (n, 1)), snr=10.0)
    kw = dict(noise_sigma=st.noise_sigma, flux=FLUX, prior=EllipticityPrior(0.3), method="fast", fallback=False)
    one = fit_map(galaxy_model, st.image, quick=None, **kw)
    n_runners, n_warm = len(fit_mod._RUNNERS), len(fit_mod._WARM)
    two = fit_map(galaxy_model, st.image, quick=(4, 2), **kw)
    # the quick pass, its refit pass and the screen's second fits ran the single pass's program
    # (their schedules are its arguments, and below 256 stamps every chunk has the first's length)
    assert (len(fit_mod._RUNNERS), len(fit_mod._WARM)) == (n_runners, n_warm)
    nit = np.asarray(two.n_iter)
    quick_rows, refit_rows = nit == 4, nit == 8
    assert np.all(quick_rows | refit_rows) and 0 < refit_rows.sum() < n // 2, np.bincount(nit)
    assert np.all(np.asarray(two.converged)[quick_rows])
    for a, b in zip(jax.tree_util.tree_leaves(two[:-1]), jax.tree_util.tree_leaves(one[:-1])):
        a, b = np.asarray(a)[refit_rows], np.asarray(b)[refit_rows]
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12) if a.dtype.kind == "f" else np.testing.assert_array_equal(a, b)
    assert np.all(np.asarray(two.decrement)[quick_rows] < 1e-16)
    np.testing.assert_allclose(np.asarray(two.flat)[quick_rows], np.asarray(one.flat)[quick_rows], atol=1e-7)
    for bad in ("fast", (0, 0), (3, 4), 3):
        with pytest.raises(ShapesValueError, match="quick"):
            fit_map(galaxy_model, st.image[:2], quick=bad, **kw)


def _pulled_and_tempered(image=None, *, noise_sigma, flux, mask):
    """The paper's galaxy with a ``numpyro.factor`` pulling e1 towards 0.5 and its masked
    likelihood tempered by ``handlers.scale`` (a power posterior)."""
    e = numpyro.sample("e", EllipticityPrior(0.3))
    numpyro.factor("pull", -20.0 * (e[0] - 0.5) ** 2)
    mean = gaussian_image(e, 1.2, flux, quad_order=12)
    with numpyro.handlers.scale(scale=0.25):
        numpyro.sample("image", dist.Normal(mean, noise_sigma).mask(mask).to_event(2), obs=image)


def test_fast_path_objective_is_the_models_whole_log_density():
    """method="fast" maximises the model's own log density, factors and scale handlers included
    (here a factor, a tempered masked likelihood, and the whole model scaled by 3): at its mode
    NumPyro's log density (autodiff of the trace) has a vanishing Newton decrement, its value is
    the fit's ``log_density`` and its Hessian the fit's. (A fit that ignored the factor or the
    scales sits about 0.1 away in e, with its Hessian off by the scale.)"""
    n = 4
    st = sims.noisy_stamps(jax.random.PRNGKey(5), jnp.tile(E_REF, (n, 1)), snr=20.0)
    mask = np.ones((10, 10), bool)
    mask[0, :4] = False
    model, kw = numpyro.handlers.scale(_pulled_and_tempered, 3.0), dict(flux=FLUX, mask=mask)
    # ``mask`` is also fit_map's own option: the model's keywords go in model_kwargs=
    res = fit_map(model, st.image, noise_sigma=st.noise_sigma, method="fast", fallback=False, model_kwargs=kw)
    assert res.status_counts()["CONVERGED"] == n, res.status_counts()

    def check(img, e):
        lp = lambda e: log_density(model, (), dict(image=img, noise_sigma=st.noise_sigma, **kw), {"e": e})[0]  # noqa: E731
        g, h = jax.grad(lp)(e), jax.hessian(lp)(e)
        return lp(e), -g @ jnp.linalg.solve(h, g), h

    lp, dec, h = jax.jit(jax.vmap(check))(st.image, res.params["e"])
    assert np.all(np.asarray(dec) < 1e-14), dec
    np.testing.assert_allclose(np.asarray(res.log_density), np.asarray(lp), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(res.hessian), -np.asarray(h), rtol=1e-8)


def _pixel_scaled(image=None, *, noise_sigma, flux):
    """A likelihood scaled per pixel by ``handlers.scale`` (an array, not a number)."""
    e = numpyro.sample("e", EllipticityPrior(0.3))
    mean = gaussian_image(e, 1.2, flux, quad_order=12)
    with numpyro.handlers.scale(scale=jnp.full((10, 10), 0.5)):
        numpyro.sample("image", dist.Normal(mean, noise_sigma).to_event(2), obs=image)


def test_fast_path_refuses_a_non_scalar_likelihood_scale():
    """method="fast" folds a scale on the image site into its pixel weights, which needs a
    number: an array scale is a typed error naming the site (the robust path takes it)."""
    st = sims.noisy_stamps(jax.random.PRNGKey(6), jnp.tile(E_REF, (2, 1)), snr=20.0)
    with pytest.raises(ShapesValueError, match="scalar handlers.scale on the observation site 'image'"):
        fit_map(_pixel_scaled, st.image, noise_sigma=st.noise_sigma, flux=FLUX, method="fast", fallback=False)


def test_fit_errors(key):
    st = sims.noisy_stamps(key, E_REF, snr=20.0)
    with pytest.raises(ShapesShapeError, match="images"):
        fit_map(galaxy_model, st.image[0, 0], noise_sigma=0.1, flux=FLUX)
    with pytest.raises(ShapesValueError, match="noise_sigma"):
        fit_map(galaxy_model, st.image, noise_sigma=-1.0, flux=FLUX)
    with pytest.raises(ShapesShapeError, match="one value per galaxy"):
        fit_map(galaxy_model, st.image, noise_sigma=jnp.ones(3), flux=FLUX)
    with pytest.raises(ShapesValueError, match="nan_policy"):
        fit_map(galaxy_model, st.image, noise_sigma=0.1, flux=FLUX, nan_policy="drop")
    for bad in (0, 2.5, True, "big", None):
        with pytest.raises(ShapesValueError, match=r"batch_size must be an integer >= 1 \(or 'auto'\)"):
            fit_map(galaxy_model, st.image, noise_sigma=0.1, flux=FLUX, batch_size=bad)
    jax.config.update("jax_enable_x64", False)
    try:
        with pytest.raises(ShapesPrecisionError, match="jax_enable_x64"):
            fit_map(galaxy_model, st.image, noise_sigma=0.1, flux=FLUX)
    finally:
        jax.config.update("jax_enable_x64", True)


def test_auto_batch_size_keeps_free_parameters_times_pixels_times_chunk_bounded():
    # the measured best chunks on the 2-core CPU: 512 for 2 free, 128 for 6 free (10 x 10 stamps)
    assert auto_batch_size(2, 100) == 512 and auto_batch_size(6, 100) == 128
    for k in range(1, 9):
        for n_pix in (25, 100, 400, 1024, 4096, 10**6):
            b = auto_batch_size(k, n_pix)
            assert b & (b - 1) == 0 and MIN_CHUNK <= b <= 512  # a power of two in range
            assert b == 512 or b == MIN_CHUNK or k * n_pix * b <= 102_400 < k * n_pix * 2 * b
    assert auto_batch_size(1, 10) == 512 and auto_batch_size(6, 10**6) == MIN_CHUNK


def test_bad_and_extreme_inputs_give_flags_or_typed_errors(key):
    st = sims.noisy_stamps(key, jnp.tile(E_REF, (3, 1)), snr=20.0)
    sigma = float(st.noise_sigma)
    kw = dict(flux=FLUX, prior=EllipticityPrior(0.3), n_starts=1)
    # all-NaN stamp in a batch: flagged, the others untouched
    imgs = st.image.at[1].set(jnp.nan)
    res = fit_map(galaxy_model, imgs, noise_sigma=sigma, nan_policy="flag", **kw)
    assert res.status_names() == ["CONVERGED", "NON_FINITE", "CONVERGED"]
    # a stamp of zeros: a valid answer (the MAP shrinks to the round galaxy) or a flag, never a silent NaN
    # (batches of 3 throughout: one compilation serves all these cases)
    zero = fit_map(galaxy_model, jnp.zeros((3, 10, 10)), noise_sigma=sigma, **kw)
    assert zero.status_names() == ["CONVERGED"] * 3 and np.all(np.isfinite(np.asarray(zero.flat)))
    # pure noise (S/N -> 0): the MAP is the prior's mode, e = 0, and the data say nothing about e
    noise_only = fit_map(galaxy_model, st.image, noise_sigma=1e6, **kw)
    assert noise_only.status_names() == ["LOW_INFORMATION"] * 3
    np.testing.assert_allclose(noise_only.params["e"], 0.0, atol=1e-6)
    # noise-free (S/N -> infinity): the truth, to high precision
    clean = sims.noiseless_stamps(jnp.tile(E_REF, (3, 1))).image
    exact = fit_map(galaxy_model, clean, noise_sigma=1e-6, **kw)
    assert exact.status_names() == ["CONVERGED"] * 3
    np.testing.assert_allclose(exact.params["e"], jnp.tile(E_REF, (3, 1)), atol=1e-8)
    # a sigma map with a zero is a typed error; masking the pixel instead works
    smap = jnp.full((10, 10), sigma).at[0, 0].set(0.0)
    with pytest.raises(ShapesValueError, match="noise_sigma"):
        fit_map(galaxy_model, st.image, noise_sigma=smap, **kw)
    mask = jnp.ones((10, 10), bool).at[0, 0].set(False)
    masked = fit_map(galaxy_model, st.image.at[:, 0, 0].set(1e3), noise_sigma=sigma, mask=mask, **kw)
    plain = fit_map(galaxy_model, st.image, noise_sigma=sigma, mask=mask, **kw)
    np.testing.assert_allclose(masked.flat, plain.flat, atol=1e-12)


# --------------------------------------------------------------------------------------
# method="fast": Levenberg–Marquardt + exact Newton on the Gaussian likelihood
# --------------------------------------------------------------------------------------


def test_fast_path_fallback_refits_the_failures_with_the_robust_path(no_continuation):
    """nu=10 MLE: stamps the fast path leaves unconverged are refitted robustly, so the
    statuses with fallback equal the robust path's and no galaxy is lost or reordered (without
    the global-mode screen, which would also screen the robust modes: tests/test_global_mode.py,
    and without the continuation pass, which would finish most of them first)."""
    n = 60
    st = sims.noisy_stamps(jax.random.PRNGKey(11), jnp.tile(E_REF, (n, 1)), snr=10.0)
    kw = dict(noise_sigma=st.noise_sigma, flux=FLUX, free="e1", iterations=3, exact_steps=1, screen_gap=None)
    bare = fit_map(galaxy_model, st.image, method="fast", fallback=False, **kw)
    redo = np.flatnonzero(~np.asarray(bare.converged))
    assert 0 < redo.size < n  # the test exercises the fallback
    fast = fit_map(galaxy_model, st.image, method="fast", **kw)
    # the robust path on the failures only, at the fallback's chunk length: the same program
    # (at another batch length XLA may vectorise differently, and a fit stopped after 3
    # iterations can then flip its status at the margin)
    robust = fit_map(galaxy_model, st.image[redo], batch_size=32, **kw)
    for a, b in zip(jax.tree_util.tree_leaves(fast[:-1]), jax.tree_util.tree_leaves(robust[:-1])):
        np.testing.assert_array_equal(np.asarray(a)[redo], np.asarray(b))
    keep = np.setdiff1d(np.arange(n), redo)
    np.testing.assert_array_equal(np.asarray(fast.flat)[keep], np.asarray(bare.flat)[keep])


def test_repeated_fast_fits_compile_nothing_whatever_the_count_of_refitted_rows(caplog):
    """A second fast fit of another batch in the same chunk length compiles nothing, though its
    refit passes and robust fallback see other counts of rows: rows are gathered, padded and
    scattered on the host (eager jnp indexing compiled a program per count) and the fallback
    runs at one fixed chunk length (it compiled one per power of two)."""
    import logging

    kw = dict(flux=FLUX, free="e1", iterations=3, exact_steps=1, method="fast")  # as the fallback test
    redo = []
    for i, n in enumerate((60, 50)):  # both padded to one chunk of 64
        st = sims.noisy_stamps(jax.random.PRNGKey(11 + i), jnp.tile(E_REF, (n, 1)), snr=10.0)
        caplog.clear()
        with jax.log_compiles(), caplog.at_level(logging.WARNING, logger="jax"):
            bare = fit_map(galaxy_model, st.image, noise_sigma=st.noise_sigma, fallback=False, **kw)
            res = fit_map(galaxy_model, st.image, noise_sigma=st.noise_sigma, **kw)
        compiled = [r.getMessage()[:120] for r in caplog.records if "Compiling" in r.getMessage()]
        redo.append(int((~np.asarray(bare.converged)).sum()))
        assert res.flat.shape == (n, 1) and np.all(np.isfinite(np.asarray(res.flat)))
    assert redo[0] != redo[1] and min(redo) > 0, redo  # the fallback ran on different counts
    assert not compiled, compiled[:3]


def test_coarse_gauss_newton_steps_give_the_models_own_mode():
    """coarse_kwargs={"quad_order": 4} (galaxy_model's default, "auto"): cheaper renders in the
    Gauss-Newton steps only; the mode, log density, Hessian and status are the full model's (the
    exact steps and the diagnosis use it), equal to the plain fast fit's where both converge."""
    n = 64
    k1, k2 = jax.random.split(jax.random.PRNGKey(2024))
    st = sims.noisy_stamps(k2, sims.population(k1, n, 0.3), snr=20.0, flux=FLUX)
    kw = dict(noise_sigma=st.noise_sigma, flux=FLUX, prior=EllipticityPrior(0.3), method="fast", fallback=False, batch_size=64)
    plain = fit_map(galaxy_model, st.image, coarse_kwargs=None, **kw)
    coarse = fit_map(galaxy_model, st.image, **kw)  # "auto": galaxy_model.coarse_kwargs
    both = np.asarray(plain.converged & coarse.converged)
    assert both.sum() >= n - 2, (plain.status_counts(), coarse.status_counts())
    np.testing.assert_allclose(np.asarray(coarse.flat)[both], np.asarray(plain.flat)[both], atol=1e-9)
    np.testing.assert_allclose(np.asarray(coarse.log_density)[both], np.asarray(plain.log_density)[both], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(coarse.hessian)[both], np.asarray(plain.hessian)[both], rtol=1e-8)
    assert np.all(np.asarray(coarse.decrement)[np.asarray(coarse.converged)] < 1e-16)
    # the reported density is the full model's at the reported mode; the coarse model's differs
    # there by far more than the tolerances above, so a diagnosis on it would fail them
    def lp(**extra):
        one = lambda img, th: log_density(galaxy_model, (), dict(image=img, noise_sigma=st.noise_sigma, flux=FLUX,  # noqa: E731
                                                                 prior=EllipticityPrior(0.3), **extra), th)[0]
        return np.asarray(jax.vmap(one)(st.image, coarse.params))

    np.testing.assert_allclose(lp(), np.asarray(coarse.log_density), rtol=1e-12)
    assert np.max(np.abs(lp(quad_order=4) / lp() - 1)) > 1e-9


def _latent_scale(image=None, noise_sigma=1.0):
    s = numpyro.sample("s", dist.LogNormal(0.0, 1.0))
    numpyro.sample("image", dist.Normal(0.0, s * noise_sigma).expand(jnp.shape(image)).to_event(2), obs=image)


def test_coarse_kwargs_auto_takes_the_models_own_where_it_applies():
    from numpyro_shapes.fit import _auto_coarse

    assert galaxy_model.coarse_kwargs == {"quad_order": 4}
    assert _auto_coarse("auto", galaxy_model, {"flux": FLUX}, "fast", 3) == {"quad_order": 4}
    assert _auto_coarse("auto", galaxy_model, {"flux": FLUX}, "fast", 1) == {"quad_order": 4}
    # the caller's own quad_order, the robust path, no exact steps, a model without one: none
    assert _auto_coarse("auto", galaxy_model, {"flux": FLUX, "quad_order": 8}, "fast", 3) is None
    assert _auto_coarse("auto", galaxy_model, {"flux": FLUX}, "robust", 3) is None
    assert _auto_coarse("auto", galaxy_model, {"flux": FLUX}, "fast", 0) is None
    assert _auto_coarse("auto", _latent_scale, {}, "fast", 3) is None
    with pytest.raises(ShapesValueError, match="coarse_kwargs must be 'auto', None or a dict"):
        _auto_coarse("coarse", galaxy_model, {}, "fast", 3)
    with pytest.raises(ShapesValueError, match="coarse_kwargs must be"):
        fit_map(galaxy_model, jnp.zeros((10, 10)), noise_sigma=1.0, flux=FLUX, method="fast", coarse_kwargs="yes")


def test_method_auto_takes_the_fast_path_where_it_can_and_the_robust_one_elsewhere(key):
    """``method="auto"`` (the default) is ``"fast"`` for a Gaussian likelihood with a fixed sigma
    (bit-equal results) and ``"robust"`` for a model the fast path refuses, whose mode is
    checked against its stationarity condition: for ``x_p ~ N(0, s^2)``, ``N`` pixels and
    ``s ~ LogNormal(0, 1)``, ``d/ds log p = -(N + 1)/s + sum(x^2)/s^3 - log(s)/s = 0``."""
    st = sims.noisy_stamps(key, jnp.tile(E_REF, (3, 1)), snr=20.0)
    auto = fit_map(galaxy_model, st.image, noise_sigma=st.noise_sigma, flux=FLUX)
    fast = fit_map(galaxy_model, st.image, noise_sigma=st.noise_sigma, flux=FLUX, method="fast")
    np.testing.assert_array_equal(np.asarray(auto.flat), np.asarray(fast.flat))
    np.testing.assert_array_equal(np.asarray(auto.status), np.asarray(fast.status))
    x = np.random.default_rng(5).normal(0.0, 2.0, (2, 10, 10))
    fit = fit_map(_latent_scale, x, noise_sigma=1.0)
    s_hat = np.asarray(fit.params["s"])
    ss = np.sum(x**2, axis=(1, 2))
    np.testing.assert_allclose(ss / s_hat**2, 100 + 1 + np.log(s_hat), rtol=1e-10)
    assert np.all(np.asarray(fit.status) == FitStatus.CONVERGED)


def test_fast_path_rejects_what_it_cannot_fit(key):
    st = sims.noisy_stamps(key, jnp.tile(E_REF, (3, 1)), snr=20.0)
    for _ in range(2):  # the check's answer is cached: the second call must refuse too
        with pytest.raises(ShapesValueError, match="sigma to be fixed"):
            fit_map(_latent_scale, st.image, noise_sigma=1.0, method="fast")
    with pytest.raises(ShapesValueError, match="method"):
        fit_map(galaxy_model, st.image, noise_sigma=1.0, flux=FLUX, method="lbfgs")
    with pytest.raises(ShapesValueError, match="exact_steps"):
        fit_map(galaxy_model, st.image, noise_sigma=1.0, flux=FLUX, method="fast", iterations=2, exact_steps=3)
    with pytest.raises(ShapesValueError, match="coarse_kwargs"):
        fit_map(galaxy_model, st.image, noise_sigma=1.0, flux=FLUX, method="robust", coarse_kwargs={"quad_order": 4})
    with pytest.raises(ShapesValueError, match="coarse_kwargs applies to the fast path only.*sigma to be fixed"):
        fit_map(_latent_scale, st.image, noise_sigma=1.0, coarse_kwargs={"quad_order": 4})  # "auto" chose robust
    with pytest.raises(ShapesValueError, match="coarse_kwargs"):
        fit_map(galaxy_model, st.image, noise_sigma=1.0, flux=FLUX, method="fast", exact_steps=0,
                coarse_kwargs={"quad_order": 4})
    # a NaN stamp is flagged, its neighbours are not touched
    res = fit_map(galaxy_model, st.image.at[1].set(jnp.nan), noise_sigma=st.noise_sigma, flux=FLUX,
                  prior=EllipticityPrior(0.3), method="fast", fallback=False, nan_policy="flag")
    assert res.status_names() == ["CONVERGED", "NON_FINITE", "CONVERGED"]


def test_start_groups_divide_the_pairs():
    from numpyro_shapes.fit import START_GROUP, _group_size

    assert START_GROUP == 8
    assert [_group_size(m) for m in (1, 3, 4, 96, 100, 300, 4096)] == [1, 1, 4, 8, 4, 4, 8]
    assert all(m % _group_size(m) == 0 for m in range(1, 500))


def test_chunking_pads_to_few_compiled_lengths():
    from numpyro_shapes.fit import MIN_CHUNK, chunk_size, map_chunks
    from numpyro_shapes._xla import SMALL_CALL_ROWS

    # every small call in chunks of one length; above it the call's own power of two
    assert chunk_size(1, 4096) == MIN_CHUNK and chunk_size(SMALL_CALL_ROWS, 4096) == MIN_CHUNK
    assert chunk_size(SMALL_CALL_ROWS + 1, 4096) == 2 * SMALL_CALL_ROWS
    assert chunk_size(10**6, 4096) == 4096 and chunk_size(5, 8) == 8 and chunk_size(100, 100) == MIN_CHUNK
    assert {chunk_size(n, 1024) for n in range(1, 5000)} == {MIN_CHUNK, 2 * SMALL_CALL_ROWS, 512, 1024}
    seen = []

    def run(a, b):
        seen.append(a.shape[0])
        return {"s": a.sum(axis=1) + b}

    a = jnp.arange(70 * 3.0).reshape(70, 3)
    out = map_chunks(run, (a, jnp.arange(70.0)), 32)
    assert set(seen) == {32}  # the short last chunk is padded, not compiled at a new length
    np.testing.assert_array_equal(out["s"], a.sum(axis=1) + jnp.arange(70.0))
    # a warm runner's chunks all start on the threads; the result is the same, in order
    warm = map_chunks(run, (a, jnp.arange(70.0)), 32, first_alone=False)
    np.testing.assert_array_equal(warm["s"], out["s"])


def test_second_fit_starts_every_chunk_at_once_and_agrees():
    """The first fit_map call of a runner marks it warm for its chunk shape; the second call
    (chunks all on the threads at once) returns the first call's results bit for bit."""
    from numpyro_shapes import fit as fit_mod

    st = sims.noisy_stamps(jax.random.PRNGKey(11), jnp.tile(E_REF, (80, 1)), snr=20.0)
    kw = dict(noise_sigma=st.noise_sigma, flux=FLUX, method="fast", quick=None, fallback=False, batch_size=32)
    fit_mod._WARM.clear()
    one = fit_map(galaxy_model, st.image, **kw)
    assert len(fit_mod._WARM) == 1
    two = fit_map(galaxy_model, st.image, **kw)
    for x, y in zip(jax.tree_util.tree_leaves(one[:-1]), jax.tree_util.tree_leaves(two[:-1])):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_priors_differing_only_in_sigma_e_share_one_compiled_fit(key):
    """A prior's parameters are traced arguments of the compiled fit: prior B (sigma_e = 0.2)
    reuses prior A's program (0.3), and its modes are B's own: the gradient of B's log posterior,
    evaluated independently with a concrete prior, vanishes there (Newton decrement < 1e-12)."""
    from numpyro_shapes import fit as fit_mod
    from numpyro_shapes.bias import correct, noise_bias

    st = sims.noisy_stamps(key, jnp.tile(E_REF, (8, 1)), snr=20.0)
    n0 = len(fit_mod._RUNNERS)
    fits = {s: fit_map(galaxy_model, st.image, noise_sigma=st.noise_sigma, flux=FLUX, prior=EllipticityPrior(s), method="fast", fallback=False)
            for s in (0.3, 0.2)}
    assert len(fit_mod._RUNNERS) - n0 <= 1  # one cached program for both priors
    for s, f in fits.items():
        assert np.all(np.asarray(f.converged))
        for i in range(8):
            kw = dict(image=st.image[i], noise_sigma=st.noise_sigma, flux=FLUX, prior=EllipticityPrior(s))
            g = jax.grad(lambda e: log_density(galaxy_model, (), kw, {"e": e})[0])(f.params["e"][i])
            assert float(g @ jnp.linalg.solve(f.hessian[i], g)) < 1e-12, (s, i)
    mod = {s: np.linalg.norm(np.asarray(f.params["e"]), axis=1) for s, f in fits.items()}
    assert mod[0.2].mean() < mod[0.3].mean()  # the narrower prior pulls harder towards e = 0
    # correct() on prior B's fits subtracts prior B's bias terms (its evaluator is shared too)
    correct(fits[0.3])
    cor = correct(fits[0.2])
    direct = noise_bias(galaxy_model, {"e": fits[0.2].params["e"][0]}, noise_sigma=st.noise_sigma, flux=FLUX, prior=EllipticityPrior(0.2))
    np.testing.assert_allclose(cor.estimate[0], fits[0.2].flat[0] - direct.total, rtol=1e-10)
