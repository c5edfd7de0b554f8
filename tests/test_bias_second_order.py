"""Second-order noise bias: exact oracles, the paper's printed forms, S/N scaling, continuum limit, MC.

Oracles, independent of any printed formula:

* the square toy ``y_j = beta^2 + N(0, sigma^2)`` whose MLE/MAP depends on ``ybar`` only, so its
  exact expectation is a 1-D Gauss-Hermite integral;
* the implicit-function oracle: the mode as a function of the noise, ``beta_hat(x, lam)`` with
  ``d = mu(beta0) + x`` and prior weight ``lam = sigma^2``, solved by Newton and differentiated
  (nested forward mode); Gaussian moments give
  ``E beta_hat - beta0 = sigma^2 [Lap g / 2 + d_lam g] + sigma^4 [Lap^2 g / 8 + d_lam Lap g / 2 + d_lam^2 g / 2] + O(sigma^6)``,
  with the mixed fourth derivatives of ``Lap^2`` from polarisation.
"""

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import pytest

from numpyro_shapes import EllipticityPrior1D, galaxy_model, sims
from numpyro_shapes.bias import (
    continuum_galaxy_model,
    noise_bias,
    nu_min,
    observation_site,
    second_order_bias,
)
from numpyro_shapes.errors import ShapesValueError
from numpyro_shapes.render import flux_from_peak

E0 = jnp.array([0.3, 0.0])
FLUX = float(flux_from_peak(E0, 1.2))
GH_Z, GH_W = np.polynomial.hermite_e.hermegauss(60)
GH_W = GH_W / GH_W.sum()


# --------------------------------------------------------------------------------------
# The square toy: exact by quadrature over ybar ~ N(beta^2, s^2)
# --------------------------------------------------------------------------------------


def _square(image=None, noise_sigma=1.0, n=4, prior=None):
    beta = numpyro.sample("beta", dist.Uniform(0.01, 10.0) if prior is None else prior)
    numpyro.sample("image", dist.Normal(jnp.full(n, beta**2), noise_sigma).to_event(1), obs=image)


def _square_map_mode(ybar, n, sigma, m0, tau):
    """Exact posterior mode of the square toy with a N(m0, tau^2) prior, by Newton (vectorised)."""
    b = np.sqrt(ybar)
    for _ in range(40):
        g = 2 * n * b * (ybar - b**2) / sigma**2 - (b - m0) / tau**2
        h = 2 * n * (ybar - 3 * b**2) / sigma**2 - 1 / tau**2
        b = b - g / h
    return b


def _expect(f, beta, s):
    """E f(ybar), ybar ~ N(beta^2, s^2), by 60-point Gauss-Hermite (nodes stay at ybar > 0)."""
    return float(np.sum(GH_W * f(beta**2 + s * GH_Z)))


@pytest.mark.parametrize("beta", [1.0, 1.3])
def test_square_toy_mle_series_to_second_order(beta):
    n, res = 4, []
    for s in (0.04, 0.02):
        t = second_order_bias(_square, {"beta": beta}, noise_sigma=s * np.sqrt(n), n=n)
        np.testing.assert_allclose(t.first_order, -(s**2) / (8 * beta**3), rtol=1e-10)
        np.testing.assert_allclose(t.intrinsic, -15 * s**4 / (128 * beta**7), rtol=1e-10)
        np.testing.assert_allclose([t.prior, t.intrinsic_prior, t.bias_on_bias_prior], 0.0, atol=1e-30)
        exact = _expect(np.sqrt, beta, s) - beta
        res.append(exact - float(t.first_order + t.intrinsic))
        # the residual is the s^6 term of the exact series, -315 s^6 / (1024 beta^11) (next: s^8)
        np.testing.assert_allclose(res[-1], -315 * s**6 / (1024 * beta**11), rtol=0.02)
    assert 55 < res[0] / res[1] < 73  # halving s divides the residual by 2^6


def test_square_toy_bias_on_bias_is_the_bias_of_b1_at_the_mle():
    """E[b1(beta_hat)] = b1 + b1[b1] + O(s^6), with b1(beta) = -s^2/(8 beta^3), beta_hat = sqrt(ybar)."""
    beta, n, res = 1.1, 4, []
    for s in (0.04, 0.02):
        t = second_order_bias(_square, {"beta": beta}, noise_sigma=s * np.sqrt(n), n=n)
        np.testing.assert_allclose(t.bias_on_bias, -15 * s**4 / (64 * beta**7), rtol=1e-10)
        exact = _expect(lambda y: -(s**2) / (8 * y**1.5), beta, s)
        res.append(exact - float(t.first_order + t.bias_on_bias))
        assert abs(res[-1]) < 0.05 * abs(float(t.bias_on_bias))
    assert 50 < res[0] / res[1] < 78  # O(s^6)


def test_square_toy_map_gaussian_prior_against_exact_posterior_mode():
    """MAP with a Gaussian prior: E[mode] - beta = b1 + b1p + b2 + b2p + O(s^6) (exact quadrature).

    The paper's printed b2p (coefficient 1 on L_p' P) leaves an O(s^4) residual; ours, O(s^6).
    """
    beta, n, m0, tau = 1.0, 4, 0.4, 0.6
    prior = dist.Normal(m0, tau)
    ours, paper, bob = [], [], []
    for s in (0.04, 0.02):
        sigma = s * np.sqrt(n)
        t = second_order_bias(_square, {"beta": beta}, noise_sigma=sigma, n=n, prior=prior)
        np.testing.assert_allclose(t.log_prior_derivs, [(m0 - beta) / tau**2, -1 / tau**2, 0.0], atol=1e-14)
        exact = _expect(lambda y: _square_map_mode(y, n, sigma, m0, tau), beta, s) - beta
        ours.append(exact - float(t.first_total + t.second_total))
        paper.append(exact - float(t.first_total + t.intrinsic + _paper_b2p(t, p_coefficient=1.0)))
        # bias-on-bias of the MAP: E[b(beta_map)] with b = b1 + b1p the first-order MAP bias
        b_fn = jax.jit(jax.vmap(lambda b: second_order_bias(_square, {"beta": b}, noise_sigma=sigma, n=n, prior=prior).first_total))
        modes = _square_map_mode(beta**2 + s * GH_Z, n, sigma, m0, tau)
        e_b = float(np.sum(GH_W * np.asarray(b_fn(jnp.asarray(modes)))))
        bob.append(e_b - float(t.first_total + t.bias_on_bias_total))
        assert abs(bob[-1]) < 0.05 * abs(float(t.bias_on_bias_total))
    assert 45 < ours[0] / ours[1] < 85  # O(s^6)
    assert 50 < bob[0] / bob[1] < 80
    assert 12 < paper[0] / paper[1] < 20  # printed form: O(s^4), it misses a s^4 term
    assert abs(paper[1]) > 100 * abs(ours[1])


# --------------------------------------------------------------------------------------
# The implicit-function oracle on a generic toy, mu_p = a_p exp(c_p beta), Student-t prior
# --------------------------------------------------------------------------------------

A = jnp.array([0.5, 1.0, 2.0, 1.5])
C = jnp.array([0.6, 1.0, 1.4, -0.7])


def _rates(image=None, noise_sigma=1.0, amp=A, rate=C, prior_loc=0.1, prior_scale=0.5):
    """mu_p = a_p exp(c_p beta): every pixel sum S_ab is distinct; t_3 prior (L_p''' != 0)."""
    beta = numpyro.sample("beta", dist.StudentT(3.0, prior_loc, prior_scale))
    numpyro.sample("image", dist.Normal(amp * jnp.exp(rate * beta), noise_sigma).to_event(1), obs=image)


def _nth(f, n):
    for _ in range(n):
        f = jax.jacfwd(f)
    return f


def _rates_by_hand(b, loc):
    """mu, mu', mu'' and L_p', L_p'' of ``_rates`` written out by hand (no NumPyro, no engine)."""
    e = A * jnp.exp(C * b)
    z, sc = (b - loc) / 0.5, 0.5  # t_3: L_p = -2 log(1 + z^2/3) + const
    lp1 = -4 * z / (3 * sc * (1 + z**2 / 3))
    lp2 = -4 / (3 * sc**2) * (1 - z**2 / 3) / (1 + z**2 / 3) ** 2
    return e, C * e, C**2 * e, lp1, lp2


@jax.jit
def _oracle(beta0, loc):
    """Series coefficients of E[mode] and E[b(mode)] at unit noise, from the implicit function.

    The mode g(x, lam) of -|mu(beta0) + x - mu(b)|^2 / 2 + lam L_p(b) by Newton (hand-written
    derivatives), differentiated in x and lam by nested forward mode.
    """
    mu0 = _rates_by_hand(beta0, loc)[0]
    p = mu0.shape[0]

    def mode(x, lam):
        def step(i, b):
            m, m1, m2, l1, l2 = _rates_by_hand(b, loc)
            r = mu0 + x - m
            return b - (jnp.sum(r * m1) + lam * l1) / (jnp.sum(r * m2 - m1**2) + lam * l2)

        return jax.lax.fori_loop(0, 12, step, beta0)

    def first_order_bias(b):  # (b1, b1 + b1p) at unit noise, from the definitions -S12/2F^2, L_p'/F
        _, m1, m2, l1, _ = _rates_by_hand(b, loc)
        f = jnp.sum(m1**2)
        b1 = -jnp.sum(m1 * m2) / (2 * f**2)
        return jnp.stack([b1, b1 + l1 / f])

    def d2(fn, u, lam):
        return _nth(lambda t: fn(t * u, lam), 2)(0.0)

    bias_at_mode = lambda x, lam: first_order_bias(mode(x, lam))  # noqa: E731
    eye = jnp.eye(p)
    iu, ju = np.triu_indices(p, 1)
    d4 = jax.vmap(lambda u: _nth(lambda t: mode(t * u, 0.0), 4)(0.0))(jnp.concatenate([eye, eye[iu] + eye[ju], eye[iu] - eye[ju]]))
    single, k = d4[:p], len(iu)
    mixed = (d4[p : p + k] + d4[p + k :] - 2 * single[iu] - 2 * single[ju]) / 12.0  # g_ppqq by polarisation
    lap = jnp.sum(jax.vmap(lambda u: d2(mode, u, 0.0))(eye))
    lap_lam = jnp.sum(jax.vmap(lambda u: jax.jacfwd(lambda lam: d2(mode, u, lam))(0.0))(eye))
    lap_bias = jnp.sum(jax.vmap(lambda u: d2(bias_at_mode, u, 0.0))(eye), axis=0)
    g_lam = lambda lam: mode(jnp.zeros(p), lam)  # noqa: E731
    return {
        "first_noise": lap / 2,
        "first_prior": jax.grad(g_lam)(0.0),
        "second_noise": (jnp.sum(single) + 2 * jnp.sum(mixed)) / 8,
        "second_prior": lap_lam / 2 + _nth(g_lam, 2)(0.0) / 2,
        "bob_noise": lap_bias[0] / 2,
        "bob_total": lap_bias[1] / 2 + jax.jacfwd(lambda lam: bias_at_mode(jnp.zeros(p), lam)[1])(0.0),
    }


def _paper_b2(t, k_sign):
    """The paper's printed intrinsic b2 (its eq. after 'For the one-parameter case'), K = k_sign * 3 S12."""
    s, f = t.sums, t.fisher
    k, p, r = k_sign * 3 * s.s12, s.s22, s.s23
    m, q = -(4 * s.s13 + 3 * s.s22), -5 * (s.s14 + 2 * s.s23)
    return (k * p / (2 * f) + k**3 / (24 * f**2) + k * m / (12 * f) + r / 2 + q / 40) / f**3


def _paper_bob(t, k_sign):
    """The paper's printed bias-on-bias b1[b1]."""
    s, f = t.sums, t.fisher
    k, p, r = k_sign * 3 * s.s12, s.s22, s.s23
    m, q = -(4 * s.s13 + 3 * s.s22), -5 * (s.s14 + 2 * s.s23)
    return (-13 * k * p / (48 * f) + 7 * k**3 / (27 * f**2) + 13 * k * m / (48 * f) - r / 4 + q / 20) / f**3


def _paper_b2p(t, p_coefficient=1.0):
    """The paper's printed prior part of b2 (section 4.1), with K = -3 S12; printed coefficient of L_p' P is 1."""
    s, f = t.sums, t.fisher
    l1, l2, l3 = t.log_prior_derivs
    k, p, m = -3 * s.s12, s.s22, -(4 * s.s13 + 3 * s.s22)
    return (p_coefficient * l1 * p + l1 * k**2 / (2 * f) + 5 * l2 * k / 6 + l1**2 * k / 2 + l1 * m / 4 + l1 * l2 * f + l3 * f / 2) / f**3


def _paper_bobp(t):
    """The paper's printed prior part of the bias-on-bias."""
    s, f = t.sums, t.fisher
    l1, l2, l3 = t.log_prior_derivs
    k, p, m = -3 * s.s12, s.s22, -(4 * s.s13 + 3 * s.s22)
    return (-3 * l1 * p / 8 + 7 * l1 * k**2 / (9 * f) + 5 * l2 * k / 6 + 2 * l1**2 * k / 3 + 3 * l1 * m / 8 + l1 * l2 * f + l3 * f / 2) / f**3


@pytest.mark.parametrize("beta0,prior_loc", [(0.3, 0.1), (-0.4, 0.5), (0.8, -0.2)])
def test_implicit_function_oracle_and_the_papers_printed_forms(beta0, prior_loc):
    sigma = 0.15
    o = _oracle(jnp.asarray(beta0), jnp.asarray(prior_loc))
    t = second_order_bias(_rates, {"beta": beta0}, noise_sigma=sigma, prior_loc=prior_loc)
    s2, s4 = sigma**2, sigma**4
    rtol = 1e-9
    np.testing.assert_allclose(t.first_order, s2 * o["first_noise"], rtol=rtol)
    np.testing.assert_allclose(t.prior, s2 * o["first_prior"], rtol=rtol)
    np.testing.assert_allclose(t.intrinsic, s4 * o["second_noise"], rtol=rtol)
    np.testing.assert_allclose(t.intrinsic_prior, s4 * o["second_prior"], rtol=rtol)
    np.testing.assert_allclose(t.bias_on_bias, s4 * o["bob_noise"], rtol=rtol)
    np.testing.assert_allclose(t.bias_on_bias_total, s4 * o["bob_total"], rtol=rtol)
    # the paper's forms, term by term ("wrong" = off by > 1e6 x the oracle's agreement)
    np.testing.assert_allclose(_paper_b2(t, -1), t.intrinsic, rtol=1e-12)  # right with K = -3 S12 ...
    assert abs(_paper_b2(t, +1) / t.intrinsic - 1) > 1e-3  # ... wrong with its printed K = +3 S12
    np.testing.assert_allclose(_paper_bob(t, -1), t.bias_on_bias, rtol=1e-12)
    assert abs(_paper_bob(t, +1) / t.bias_on_bias - 1) > 1e-3
    np.testing.assert_allclose(_paper_bobp(t), t.bias_on_bias_prior, rtol=1e-12)  # printed b1[b1]_p is right
    np.testing.assert_allclose(_paper_b2p(t, 0.25), t.intrinsic_prior, rtol=1e-12)  # L_p' P / 4, not L_p' P
    assert abs(_paper_b2p(t, 1.0) / t.intrinsic_prior - 1) > 1e-3
    # Gaussian noise: K = -3 J (the paper prints +3/(n sigma^2) sum I' I'' for K)
    f1 = noise_bias(_rates, {"beta": beta0}, noise_sigma=sigma, prior_loc=prior_loc, method="loglik")
    np.testing.assert_allclose(f1.first_order[0], t.first_order, rtol=1e-12)
    np.testing.assert_allclose(-t.sums.s12 / (2 * t.fisher**2), t.first_order, rtol=1e-14)


# --------------------------------------------------------------------------------------
# The galaxy: S/N scaling, nu_min, continuum limit
# --------------------------------------------------------------------------------------

TERMS = ("first_order", "prior", "intrinsic", "intrinsic_prior", "bias_on_bias", "bias_on_bias_prior")


def test_galaxy_terms_scale_as_inverse_powers_of_snr_and_nu_min_is_noise_independent():
    kw = dict(flux=FLUX, free="e1", prior=EllipticityPrior1D(0.3))
    s1 = float(sims.noise_sigma_for_snr(40.0))
    a = second_order_bias(galaxy_model, {"e1": 0.3}, noise_sigma=s1, **kw)
    b = second_order_bias(galaxy_model, {"e1": 0.3}, noise_sigma=2 * s1, **kw)
    for name, power in zip(TERMS, (2, 2, 4, 4, 4, 4)):  # b1 ∝ ν^-2, b2 ∝ ν^-4
        np.testing.assert_allclose(getattr(b, name) / getattr(a, name), 2.0**power, rtol=1e-12, err_msg=name)
        assert abs(float(getattr(a, name))) > 0
    na = nu_min(a, sims.snr_for_noise_sigma(s1))
    nb = nu_min(b, sims.snr_for_noise_sigma(2 * s1))
    np.testing.assert_allclose(na.equal, nb.equal, rtol=1e-12)
    np.testing.assert_allclose(na.ten_percent, np.sqrt(10) * na.equal, rtol=1e-14)
    # by definition: at nu_min the intrinsic second-order bias equals the first-order one
    for nu, frac in ((na.equal, 1.0), (na.ten_percent, 0.1)):
        t = second_order_bias(galaxy_model, {"e1": 0.3}, noise_sigma=sims.noise_sigma_for_snr(nu), **kw)
        np.testing.assert_allclose(abs(t.second_total), frac * abs(t.first_total), rtol=1e-10)
    # default snr: the model's own S/N sqrt(sum mu^2 / sigma^2) (= the paper's nu here: e = e_ref)
    np.testing.assert_allclose(nu_min(a).equal, na.equal, rtol=1e-10)
    with pytest.raises(ShapesValueError, match="snr"):
        nu_min(a, -1.0)


def test_continuum_limit_biases_are_equal_for_e1_and_e2_but_pixelised_ones_differ():
    sigma = float(sims.noise_sigma_for_snr(10.0))
    kw = dict(noise_sigma=sigma, flux=FLUX, prior=EllipticityPrior1D(0.3))  # MAP: noise and prior terms
    c1 = second_order_bias(continuum_galaxy_model, {"e1": 0.3}, free="e1", **kw)
    c2 = second_order_bias(continuum_galaxy_model, {"e2": 0.3}, free="e2", **kw)
    p1 = second_order_bias(galaxy_model, {"e1": 0.3}, free="e1", **kw)
    p2 = second_order_bias(galaxy_model, {"e2": 0.3}, free="e2", **kw)
    for name in TERMS:
        np.testing.assert_allclose(getattr(c1, name), getattr(c2, name), rtol=1e-10, err_msg=name)
        assert abs(getattr(p1, name) / getattr(p2, name) - 1) > 0.02, name  # the grid breaks isotropy


def test_pixelised_terms_converge_to_the_continuum_as_pixel_size_squared():
    sigma = float(sims.noise_sigma_for_snr(10.0))
    kw = dict(noise_sigma=sigma, flux=FLUX, free="e1")
    rel = []
    for h in (0.5, 0.25):
        n = int(round(10 / h))
        p = second_order_bias(galaxy_model, {"e1": 0.3}, pixel_scale=h, shape=(n, n), **kw)
        c = second_order_bias(continuum_galaxy_model, {"e1": 0.3}, pixel_scale=h, **kw)
        rel.append([float(getattr(p, k) / getattr(c, k) - 1) for k in ("first_order", "intrinsic", "bias_on_bias")])
    ratio = np.array(rel[0]) / np.array(rel[1])
    assert np.all((ratio > 3.5) & (ratio < 4.5)), ratio  # pixel window: O(h^2)


def test_second_order_needs_one_free_parameter():
    with pytest.raises(ShapesValueError, match="params.*one free scalar"):
        second_order_bias(galaxy_model, {"e": E0}, noise_sigma=0.05, flux=FLUX)
    with pytest.raises(ShapesValueError, match="free"):
        second_order_bias(continuum_galaxy_model, {"e1": 0.3}, noise_sigma=0.05, flux=FLUX, free="g1")
    with pytest.raises(ShapesValueError, match="order must be an integer >= 9"):
        second_order_bias(continuum_galaxy_model, {"e1": 0.3}, noise_sigma=0.05, flux=FLUX, order=4)
    with pytest.raises(ShapesValueError, match="noise_sigma"):
        continuum_galaxy_model(noise_sigma=-1.0, flux=FLUX)


def test_vmap_over_galaxies_matches_single_evaluations():
    kw = dict(noise_sigma=0.05, flux=FLUX, free="e1", prior=EllipticityPrior1D(0.3))
    es = jnp.array([-0.2, 0.1, 0.45])
    batched = jax.jit(jax.vmap(lambda e: second_order_bias(galaxy_model, {"e1": e}, **kw)))(es)
    for i, e in enumerate(es):
        single = second_order_bias(galaxy_model, {"e1": e}, **kw)
        for name in TERMS:
            np.testing.assert_allclose(getattr(batched, name)[i], getattr(single, name), rtol=1e-12)


# --------------------------------------------------------------------------------------
# Monte Carlo on the paper's galaxy setup (1-D e1 MLE)
# --------------------------------------------------------------------------------------


def _newton_mle(model, images, beta0, n_steps=6, **kw):
    """MLE of a one-parameter Gaussian-pixel model by Newton steps from ``beta0`` (vectorised)."""
    name = "e1"

    def mean(b):
        return observation_site(model, {name: b}, **kw)[0].ravel()

    def one(d):
        def step(b, _):
            m, m1, m2 = mean(b), jax.jacfwd(mean)(b), jax.jacfwd(jax.jacfwd(mean))(b)  # mu, mu', mu''
            r = d - m
            return b - jnp.sum(r * m1) / jnp.sum(r * m2 - m1**2), None

        return jax.lax.scan(step, jnp.asarray(beta0, float), None, length=n_steps)[0]

    return jax.jit(jax.vmap(one))(images.reshape(images.shape[0], -1))


def _antithetic_stamps(key, snr, n_pairs):
    """Paper-setup stamps at e = (0.3, 0) in antithetic pairs d = mu ± n (rows i and i + n_pairs)."""
    st = sims.noisy_stamps(key, jnp.tile(E0, (n_pairs, 1)), snr=snr)
    clean = sims.noiseless_stamps(E0).image[0]
    noise = st.image - clean
    return jnp.concatenate([clean + noise, clean - noise]), noise, float(st.noise_sigma)


def _control_variate(noise, sigma, model_kw):
    """q - E q for q = Z1 Z2/F^2 - 3 S12 Z1^2/(2F^3), Z_a = sum_p n_p mu^(a)_p / sigma^2 at the truth.

    Gaussian noise: E Z1 Z2 = S12, E Z1^2 = F, so E q = S12/F^2 - 3 S12/(2F^2) exactly, whatever
    the bias formulas say; q is the leading (quadratic) fluctuation of a pair mean."""
    kw = dict(model_kw, noise_sigma=sigma)
    mean = lambda b: observation_site(galaxy_model, {"e1": b}, **kw)[0].ravel()  # noqa: E731
    m1, m2 = jax.jacfwd(mean)(0.3), jax.jacfwd(jax.jacfwd(mean))(0.3)
    f, s12 = jnp.sum(m1**2) / sigma**2, jnp.sum(m1 * m2) / sigma**2
    flat = noise.reshape(noise.shape[0], -1)
    z1, z2 = flat @ m1 / sigma**2, flat @ m2 / sigma**2
    return np.asarray(z1 * z2 / f**2 - 3 * s12 * z1**2 / (2 * f**3) - (s12 / f**2 - 1.5 * s12 / f**2))


def _pair_bias(x, cv):
    """Per-pair mean of an e1 estimate minus the truth, minus the control variate."""
    x = np.asarray(x)
    n = cv.shape[0]
    return (x[:n] + x[n:]) / 2 - 0.3 - cv


def _mean_se(x):
    return float(np.mean(x)), float(np.std(x, ddof=1) / np.sqrt(x.size))


@pytest.mark.slow  # a long statistical run: in `-m slow`, out of the default run
def test_mc_first_order_corrected_mle_at_snr_40_leaves_the_predicted_second_order_residual(key):
    from numpyro_shapes.fit import fit_map

    model_kw = dict(flux=FLUX, free="e1")
    images, noise, sigma = _antithetic_stamps(key, 40.0, 1500)
    b_hat = _newton_mle(galaxy_model, images, 0.3, noise_sigma=sigma, **model_kw)
    b1 = jax.jit(jax.vmap(lambda b: noise_bias(galaxy_model, {"e1": b}, noise_sigma=sigma, **model_kw).first_order[0]))(b_hat)
    cv = _control_variate(noise, sigma, model_kw)
    raw, cor = _pair_bias(b_hat, cv), _pair_bias(b_hat - b1, cv)
    t = second_order_bias(galaxy_model, {"e1": 0.3}, noise_sigma=sigma, flux=FLUX, free="e1")
    raw_m, raw_se = _mean_se(raw)
    cor_m, cor_se = _mean_se(cor)
    assert abs(raw_m - float(t.first_order + t.intrinsic)) < 4 * raw_se  # E beta_hat - beta = b1 + b2
    assert abs(cor_m - float(t.residual_first_corrected)) < 4 * cor_se  # = b2 - b1[b1]
    assert abs(cor_m) > 4 * cor_se  # the second-order residual is really there ...
    assert abs(raw_m) > 10 * (abs(cor_m) + 4 * cor_se)  # ... and >= 10x smaller than the raw bias
    # the Newton MLE is fit_map's MLE (checked on a subset)
    sub = np.arange(0, images.shape[0], images.shape[0] // 4)[:4]
    fit = fit_map(galaxy_model, images[sub], noise_sigma=sigma, flux=FLUX, free="e1", n_starts=1)
    assert np.all(np.asarray(fit.converged))
    np.testing.assert_allclose(fit.params["e1"], b_hat[sub], atol=1e-10)


def _fit_mc(key, snr, n_pairs, prior):
    """fit_map (global search) on antithetic pairs: per-pair raw and first-order corrected e1 bias."""
    from numpyro_shapes.bias import correct
    from numpyro_shapes.fit import fit_map

    images, noise, sigma = _antithetic_stamps(key, snr, n_pairs)
    fit = fit_map(galaxy_model, images, noise_sigma=sigma, flux=FLUX, free="e1", prior=prior, n_starts=1, batch_size=1000)
    cor = correct(fit)
    ok = np.asarray(cor.valid[:n_pairs] & cor.valid[n_pairs:])
    cv = _control_variate(noise, sigma, dict(flux=FLUX, free="e1", prior=prior))
    raw, est = _pair_bias(cor.raw[:, 0], cv)[ok], _pair_bias(cor.estimate[:, 0], cv)[ok]
    return raw, est, ok.mean(), sigma


@pytest.mark.slow
@pytest.mark.parametrize("prior", [None, EllipticityPrior1D(0.3)], ids=["mle", "map"])
def test_mc_snr_10_first_order_correction_mle_and_map(key, prior):
    """Paper (sec. 4.2): at nu = 10 a first-order correction takes the MAP bias from O(1e-1) to
    O(1e-3) (relative to e0) and makes the MLE worse. We measure: MAP as claimed; MLE no better
    (within errors unchanged, not worse). Numbers: docs/api/bias.md."""
    raw, cor, frac_ok, sigma = _fit_mc(jax.random.fold_in(key, 10), 10.0, 4000, prior)
    raw_m, raw_se = _mean_se(raw)
    cor_m, cor_se = _mean_se(cor)
    t = second_order_bias(galaxy_model, {"e1": 0.3}, noise_sigma=sigma, flux=FLUX, free="e1", prior=prior)
    print(f"nu=10 {'MAP' if prior else 'MLE'}: pairs kept {frac_ok:.4f}; raw {raw_m:.3e} ± {raw_se:.1e}; "
          f"corrected {cor_m:.3e} ± {cor_se:.1e}; predicted b1 {float(t.first_total):.3e}, "
          f"residual b2 - b1[b1] {float(t.residual_first_corrected):.3e}")
    assert abs(raw_m) > 10 * raw_se  # the raw bias is detected
    if prior is not None:
        assert abs(cor_m) + 3 * cor_se < 0.1 * abs(raw_m)  # MAP: the correction removes >90%
    else:
        assert abs(cor_m) - 3 * cor_se > 0.5 * abs(raw_m)  # MLE: the correction does not help
