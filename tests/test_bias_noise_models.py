"""Bias engine with other noise models: correlated Gaussian (whitening) and Poisson pixel noise.

Exact checks (white covariance = the Normal model; Poisson Cox-Snell = the Gaussian formula with
variance map mu, derived on the Beyond-the-paper page) and Monte Carlo at S/N 40 within 2 sigma.
"""

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import pytest

from numpyro_shapes import sims
from numpyro_shapes.bias import first_order_gaussian, noise_bias, second_order_bias
from numpyro_shapes.errors import ShapesValueError
from numpyro_shapes.models import render_mean
from numpyro_shapes.render import flux_from_peak

E0 = jnp.array([0.3, 0.0])
FLUX = float(flux_from_peak(E0, 1.2))
SHAPE = (10, 10)


def _render_e1(e1, amp=1.0):
    e = jnp.stack([e1, 0.0])
    return amp * render_mean(e, 1.2, FLUX, jnp.zeros(2), shape=SHAPE, quad_order=12).ravel()


def _correlated_model(image=None, tril=None):
    e1 = numpyro.sample("e1", dist.Uniform(-1.0, 1.0))
    numpyro.sample("image", dist.MultivariateNormal(_render_e1(e1), scale_tril=tril), obs=image)


def _poisson_model(image=None, amp=1.0, sky=1.0):
    e1 = numpyro.sample("e1", dist.Uniform(-1.0, 1.0))
    numpyro.sample("image", dist.Poisson(sky + _render_e1(e1, amp)).to_event(1), obs=image)


def _covariance(sigma, length=0.8, rho=0.5):
    """Stationary pixel covariance: sigma^2 [(1 - rho) I + rho exp(-|x_p - x_q|^2 / 2 l^2)]."""
    yy, xx = np.mgrid[: SHAPE[0], : SHAPE[1]]
    pos = np.stack([xx.ravel(), yy.ravel()], -1)
    d2 = ((pos[:, None] - pos[None]) ** 2).sum(-1)
    return sigma**2 * ((1 - rho) * np.eye(pos.shape[0]) + rho * np.exp(-d2 / (2 * length**2)))


def _gaussian_e1(image=None, noise_sigma=1.0, amp=1.0):
    e1 = numpyro.sample("e1", dist.Uniform(-1.0, 1.0))
    numpyro.sample("image", dist.Normal(_render_e1(e1, amp), noise_sigma).to_event(1), obs=image)


def test_white_covariance_equals_the_independent_model():
    sig = float(sims.noise_sigma_for_snr(20.0))
    tril = sig * jnp.eye(100)
    a = noise_bias(_correlated_model, {"e1": 0.3}, tril=tril)
    b = noise_bias(_gaussian_e1, {"e1": 0.3}, noise_sigma=sig)
    np.testing.assert_allclose(a.first_order, b.first_order, rtol=1e-11)
    np.testing.assert_allclose(a.fisher, b.fisher, rtol=1e-11)
    s2a, s2b = second_order_bias(_correlated_model, {"e1": 0.3}, tril=tril), second_order_bias(_gaussian_e1, {"e1": 0.3}, noise_sigma=sig)
    np.testing.assert_allclose(s2a.intrinsic, s2b.intrinsic, rtol=1e-10)


def test_correlated_noise_two_routes_agree_and_differ_from_white():
    sig = float(sims.noise_sigma_for_snr(20.0))
    tril = jnp.linalg.cholesky(jnp.asarray(_covariance(sig)))
    a = noise_bias(_correlated_model, {"e1": 0.3}, tril=tril)
    b = noise_bias(_correlated_model, {"e1": 0.3}, tril=tril, method="loglik")
    np.testing.assert_allclose(a.first_order, b.first_order, rtol=1e-10)
    white = noise_bias(_gaussian_e1, {"e1": 0.3}, noise_sigma=sig)
    assert abs(float(a.first_order[0] / white.first_order[0]) - 1) > 0.2  # the covariance matters


def test_poisson_cox_snell_equals_the_gaussian_formula_with_variance_mu():
    amp, sky = 50.0, 20.0
    a = noise_bias(_poisson_model, {"e1": 0.3}, amp=amp, sky=sky)
    mean = lambda t: sky + _render_e1(t[0], amp)  # noqa: E731
    t0 = jnp.array([0.3])
    b, f = first_order_gaussian(jax.jacfwd(mean)(t0), jax.jacfwd(jax.jacfwd(mean))(t0), 1.0 / mean(t0))
    np.testing.assert_allclose(a.first_order, b, rtol=1e-10)
    np.testing.assert_allclose(a.fisher, f, rtol=1e-10)
    with pytest.raises(ShapesValueError, match="Gaussian pixel noise"):
        second_order_bias(_poisson_model, {"e1": 0.3}, amp=amp, sky=sky)


# --------------------------------------------------------------------------------------
# Monte Carlo at S/N 40
# --------------------------------------------------------------------------------------


def _newton(loglik_derivs, data, n_steps=8):
    """1-D MLE of e1 per row of ``data`` by Newton from the truth (the basin at S/N 40)."""

    def one(d):
        def step(b, _):
            g, h = loglik_derivs(b, d)
            return b - g / h, None

        return jax.lax.scan(step, jnp.asarray(0.3), None, length=n_steps)[0]

    return jax.jit(jax.vmap(one))(data)


def _derivs(f, b):
    return f(b), jax.jacfwd(f)(b), jax.jacfwd(jax.jacfwd(f))(b)


@pytest.mark.slow  # a long statistical run: in `-m slow`, out of the default run
def test_mc_correlated_noise_first_and_second_order_within_two_sigma(key):
    n_pairs = 3000
    sig = float(sims.noise_sigma_for_snr(40.0))
    tril = jnp.linalg.cholesky(jnp.asarray(_covariance(sig)))
    mu0 = _render_e1(jnp.asarray(0.3))
    noise = jax.random.normal(jax.random.fold_in(key, 11), (n_pairs, 100)) @ tril.T
    data = jnp.concatenate([mu0 + noise, mu0 - noise])
    linv = jax.scipy.linalg.solve_triangular(tril, jnp.eye(100), lower=True)
    white = lambda b: linv @ _render_e1(b)  # noqa: E731  (jet has no triangular-solve rule)

    def derivs(b, d):
        m, m1, m2 = _derivs(white, b)
        r = linv @ d - m
        return jnp.sum(r * m1), jnp.sum(r * m2 - m1**2)

    e1 = np.asarray(_newton(derivs, data))
    _, m1, _ = _derivs(white, jnp.asarray(0.3))
    z1 = np.asarray((noise @ linv.T) @ m1)
    pair = (e1[:n_pairs] + e1[n_pairs:]) / 2 - 0.3  # odd orders cancel in the pair
    # control variate: delta_2's Z1^2 part; E Z1^2 = F exactly, so z1^2/F - 1 has mean zero
    f = float(jnp.sum(m1**2))
    cv = z1**2 / f - 1.0
    beta = np.cov(pair, cv)[0, 1] / np.var(cv, ddof=1)
    x = pair - beta * cv
    mean, se = x.mean(), x.std(ddof=1) / np.sqrt(x.size)
    t = second_order_bias(_correlated_model, {"e1": 0.3}, tril=tril)
    pred = float(t.first_order + t.intrinsic)
    print(f"correlated, S/N 40: MC {mean:.3e} ± {se:.1e}, predicted b1 + b2 {pred:.3e} (b1 {float(t.first_order):.3e})")
    assert abs(mean - pred) < 2 * se
    assert abs(mean) > 10 * se  # the bias is resolved


@pytest.mark.slow  # a long statistical run: in `-m slow`, out of the default run
def test_mc_poisson_first_order_within_two_sigma(key):
    n = 12000
    sky = 50.0
    amp = 40.0 * np.sqrt(sky) / float(sims.reference_norm())  # S/N 40 against the sky noise
    rate0 = sky + _render_e1(jnp.asarray(0.3), amp)
    data = jax.random.poisson(jax.random.fold_in(key, 12), rate0, (n, 100)).astype(jnp.float64)
    rate = lambda b: sky + _render_e1(b, amp)  # noqa: E731

    def derivs(b, d):  # L = sum d log mu - mu
        m, m1, m2 = _derivs(rate, b)
        return jnp.sum((d / m - 1) * m1), jnp.sum((d / m - 1) * m2 - d * m1**2 / m**2)

    e1 = np.asarray(_newton(derivs, data))
    _, m1, _ = _derivs(rate, jnp.asarray(0.3))
    f = float(jnp.sum(m1**2 / rate0))
    delta1 = np.asarray((data - rate0) @ (m1 / rate0)) / f  # E = 0 exactly: a control variate
    x = e1 - 0.3 - delta1
    mean, se = x.mean(), x.std(ddof=1) / np.sqrt(n)
    t = noise_bias(_poisson_model, {"e1": 0.3}, amp=amp, sky=sky)
    naive = noise_bias(_gaussian_e1, {"e1": 0.3}, noise_sigma=np.sqrt(sky), amp=amp).first_order[0]  # sky-only variance
    print(f"Poisson, S/N 40: MC {mean:.3e} ± {se:.1e}, predicted b1 {float(t.first_order[0]):.3e}; sky-only Gaussian {float(naive):.3e}")
    assert abs(mean - float(t.first_order[0])) < 2 * se
    assert abs(mean) > 10 * se
    assert abs(mean - float(naive)) > 5 * se  # the galaxy's own photon noise matters: sky-only is rejected


def _sigma_map(sigma):
    """A per-pixel noise map with the mean variance sigma^2: noisier towards the right edge (x 0.5 to 1.5)."""
    ramp = np.linspace(0.5, 1.5, SHAPE[1])[None, :] * np.ones(SHAPE)
    return sigma * np.sqrt(ramp / ramp.mean())


@pytest.mark.slow  # a long statistical run: in `-m slow`, out of the default run
def test_mc_variance_map_first_and_second_order_within_two_sigma(key):
    """Per-pixel variance map at S/N 40: MC mean bias of the 1-D e1 MLE vs b1 + b2 from the map,
    within 2 sigma. (For this ramp a uniform noise of the same mean variance predicts nearly
    the same bias, -6.43e-4 against -6.32e-4: printed, not asserted.)"""
    n_pairs = 3000
    smap = jnp.asarray(_sigma_map(float(sims.noise_sigma_for_snr(40.0))))
    w = (1.0 / smap**2).ravel()
    mu0 = _render_e1(jnp.asarray(0.3))
    noise = jax.random.normal(jax.random.fold_in(key, 13), (n_pairs, 100)) * smap.ravel()
    data = jnp.concatenate([mu0 + noise, mu0 - noise])

    def derivs(b, d):
        m, m1, m2 = _derivs(_render_e1, b)
        r = d - m
        return jnp.sum(w * r * m1), jnp.sum(w * (r * m2 - m1**2))

    e1 = np.asarray(_newton(derivs, data))
    _, m1, _ = _derivs(_render_e1, jnp.asarray(0.3))
    f = float(jnp.sum(w * m1**2))
    cv = np.asarray(noise @ (w * m1)) ** 2 / f - 1.0  # Z1^2 / F - 1: mean zero exactly
    pair = (e1[:n_pairs] + e1[n_pairs:]) / 2 - 0.3
    beta = np.cov(pair, cv)[0, 1] / np.var(cv, ddof=1)
    x = pair - beta * cv
    mean, se = x.mean(), x.std(ddof=1) / np.sqrt(x.size)
    t = second_order_bias(_gaussian_e1, {"e1": 0.3}, noise_sigma=smap.ravel())
    uniform = second_order_bias(_gaussian_e1, {"e1": 0.3}, noise_sigma=float(jnp.sqrt(jnp.mean(smap**2))))
    pred, pred_u = float(t.first_order + t.intrinsic), float(uniform.first_order + uniform.intrinsic)
    print(f"variance map, S/N 40: MC {mean:.3e} ± {se:.1e}, predicted {pred:.3e}; uniform noise {pred_u:.3e}")
    assert abs(mean - pred) < 2 * se
    assert abs(mean) > 10 * se
