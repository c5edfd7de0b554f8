"""Multivariate second-order bias (beyond the paper): exact oracles and Monte Carlo.

* the Gaussian-expectation rule is exact on random even quartics (brute-force Isserlis);
* for one parameter every term equals the paper-corrected closed forms of ``second_order_gaussian``;
* an independent implicit-function oracle in two parameters: the mode of a 5-pixel toy as a
  function of the pixel noise (Newton, hand-written derivatives), differentiated by nested
  forward mode, with Gaussian moments taken over the pixels by polarisation;
* Monte Carlo on the paper's galaxy with both ellipticity components free (and in the
  6-parameter model): antithetic noise pairs with the exact quadratic term as a control variate.
"""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import pytest
from jax.experimental import jet
from jax.flatten_util import ravel_pytree

from numpyro_shapes import galaxy_model, sims
from numpyro_shapes.bias import (
    correct,
    multivariate_second_order,
    observation_site,
    pixel_sums,
    second_order_bias,
    second_order_expansion,
    second_order_gaussian,
)
from numpyro_shapes.expansion import even_quartic_expectation
from numpyro_shapes.render import flux_from_peak

E0 = jnp.array([0.3, 0.0])
FLUX = float(flux_from_peak(E0, 1.2))


def _nth(f, n):
    for _ in range(n):
        f = jax.jacfwd(f)
    return f


def test_even_quartic_rule_is_exact_against_isserlis():
    d = 4
    rng = np.random.default_rng(3)
    c0, a, b = rng.normal(), rng.normal(size=(d, d)), rng.normal(size=(d, d, d, d))

    def q(u):
        return c0 + u @ a @ u + jnp.einsum("ijkl,i,j,k,l->", b, u, u, u, u)

    # Isserlis by brute force: E u_i u_j = delta_ij, E u_i u_j u_k u_l = dd + dd + dd
    eye = np.eye(d)
    want = c0 + np.trace(a)
    for i, j, k, l in itertools.product(range(d), repeat=4):
        want += b[i, j, k, l] * (eye[i, j] * eye[k, l] + eye[i, k] * eye[j, l] + eye[i, l] * eye[j, k])
    np.testing.assert_allclose(even_quartic_expectation(q, d), want, rtol=1e-12)


# --------------------------------------------------------------------------------------
# One parameter: the closed forms
# --------------------------------------------------------------------------------------


def test_one_parameter_reduces_to_the_closed_forms():
    amp, rate, w = jnp.array([0.5, 1.0, 2.0, 1.5]), jnp.array([0.6, 1.0, 1.4, -0.7]), jnp.array([1.0, 2.0, 0.5, 1.5])
    b0 = jnp.array([0.2])
    mu = lambda t: amp * jnp.exp(rate * t[0])  # noqa: E731
    lp = lambda t: -2 * jnp.log(1 + ((t[0] - 0.1) / 0.5) ** 2 / 3)  # noqa: E731
    derivs = tuple(_nth(mu, m)(b0) for m in range(1, 5))
    ell = tuple(_nth(lp, m)(b0) for m in range(1, 4))
    mv = second_order_expansion(derivs, w, ell)
    stack = jnp.stack([mu(b0)] + [d.reshape(-1) for d in derivs])
    cf = second_order_gaussian(pixel_sums(stack, w), tuple(x.reshape(-1)[0] for x in ell))
    for name in ("first_order", "prior", "intrinsic", "intrinsic_prior", "bias_on_bias", "bias_on_bias_prior"):
        np.testing.assert_allclose(getattr(mv, name)[0], getattr(cf, name), rtol=1e-10, err_msg=name)
    assert abs(float(cf.intrinsic_prior)) > 1e-3 and abs(float(cf.bias_on_bias)) > 1e-3  # not trivially zero


def test_galaxy_one_parameter_through_the_model():
    sig = float(sims.noise_sigma_for_snr(20.0))
    kw = dict(noise_sigma=sig, flux=FLUX, free="e1")
    cf = second_order_bias(galaxy_model, {"e1": 0.3}, **kw)
    mv = multivariate_second_order(galaxy_model, {"e1": jnp.asarray(0.3)}, **kw)
    for name in ("first_order", "intrinsic", "bias_on_bias"):
        np.testing.assert_allclose(getattr(mv, name)[0], getattr(cf, name), rtol=1e-9, err_msg=name)


# --------------------------------------------------------------------------------------
# Two parameters: the implicit-function oracle
# --------------------------------------------------------------------------------------

AMP = jnp.array([0.8, 1.2, 0.5, 1.0, 1.5])
R1 = jnp.array([0.6, -0.4, 1.1, 0.3, -0.9])
R2 = jnp.array([0.2, 0.9, -0.5, -1.2, 0.4])
R12 = jnp.array([0.3, -0.2, 0.5, 0.1, -0.4])
W = jnp.array([1.0, 1.5, 0.7, 1.2, 0.9])  # 1 / sigma_p^2
PRIOR_LOC, PRIOR_PREC = jnp.array([0.1, -0.2]), jnp.array([[2.0, 0.6], [0.6, 1.5]])


def _toy_mean(t):
    return AMP * jnp.exp(R1 * t[0] + R2 * t[1] + R12 * t[0] * t[1])


def _toy_log_prior(t):  # bivariate t_3-like: non-zero third derivatives
    z = t - PRIOR_LOC
    return -2.5 * jnp.log1p(z @ PRIOR_PREC @ z / 3)


def _toy_model(image=None, noise_sigma=1.0, prior=True):
    if prior:  # log density -5/2 log(1 + z^T P z / 3) + const: _toy_log_prior
        tril = jnp.linalg.cholesky(jnp.linalg.inv(PRIOR_PREC))
        t = numpyro.sample("t", dist.MultivariateStudentT(3.0, PRIOR_LOC, tril))
    else:
        t = numpyro.sample("t", dist.ImproperUniform(dist.constraints.real_vector, (), (2,)))  # flat: the MLE
    numpyro.sample("image", dist.Normal(_toy_mean(t), noise_sigma).to_event(1), obs=image)


def _oracle(theta0):
    """E[mode] and E[b(mode)] series coefficients from the mode as a function of the noise.

    Mode g(x, lam) of -sum_p w_p (mu_p(theta0) + x_p - mu_p(t))^2 / 2 + lam L_p(t), by Newton.
    Noise s x with x ~ N(0, 1/w) and prior weight lam = s^2 (lam = 0: the MLE): E[mode] - theta0
    is s^2 E[c_2] + s^4 E[c_4] + ..., c_n the s^n Taylor coefficient of g(s x, lam0 s^2) (jet);
    the bias of b(mode) = s^2 b_unit(mode) is s^4 E[c_2 of b_unit(g(s x, lam0 s^2))].
    """
    mu0 = _toy_mean(theta0)
    p = mu0.shape[0]

    def derivs(t):  # mu, mu_a, mu_ab and the prior's gradient and Hessian, by hand
        mu = _toy_mean(t)
        eta = jnp.stack([R1 + R12 * t[1], R2 + R12 * t[0]], axis=-1)  # (P, 2)
        m1 = mu[:, None] * eta
        m2 = mu[:, None, None] * (eta[:, :, None] * eta[:, None, :] + R12[:, None, None] * (1 - jnp.eye(2)))
        z = t - PRIOR_LOC
        den = 1 + z @ PRIOR_PREC @ z / 3
        gq = 2 * PRIOR_PREC @ z / 3
        return mu, m1, m2, -2.5 * gq / den, -2.5 * (2 * PRIOR_PREC / 3 / den - jnp.outer(gq, gq) / den**2)

    def grad_hess(t, x, lam):  # of the objective
        mu, m1, m2, lg, lh = derivs(t)
        r = mu0 + x - mu
        g = jnp.einsum("p,p,pa->a", W, r, m1) + lam * lg
        h = jnp.einsum("p,p,pab->ab", W, r, m2) - jnp.einsum("p,pa,pb->ab", W, m1, m1) + lam * lh
        return g, h

    def mode(x, lam):
        # Newton from theta0, the exact mode at x = 0, lam = 0: after n steps the error is
        # O(eps^(2^n)), so 3 steps give every Taylor coefficient through order 7 exactly
        t = theta0
        for _ in range(3):
            g, h = grad_hess(t, x, lam)
            det = h[0, 0] * h[1, 1] - h[0, 1] * h[1, 0]  # 2x2 solve by hand
            t = t - jnp.stack([h[1, 1] * g[0] - h[0, 1] * g[1], h[0, 0] * g[1] - h[1, 0] * g[0]]) / det
        return t

    def first_order(t):  # (b1, b1 + b1p) from the definitions at t
        _, j, h, lg, _ = derivs(t)
        f = jnp.einsum("p,pa,pb->ab", W, j, j)
        fi = jnp.stack([jnp.stack([f[1, 1], -f[0, 1]]), jnp.stack([-f[1, 0], f[0, 0]])]) / (f[0, 0] * f[1, 1] - f[0, 1] * f[1, 0])
        b1 = -0.5 * fi @ jnp.einsum("p,pj,km,pkm->j", W, j, fi, h)
        return jnp.stack([b1, b1 + fi @ lg])

    sd = 1.0 / jnp.sqrt(W)
    eye = jnp.eye(p) * sd[:, None]  # noise directions scaled by sigma_p
    iu, ju = np.triu_indices(p, 1)
    dirs = jnp.concatenate([eye, eye[iu] + eye[ju], eye[iu] - eye[ju]])

    def coefficients(fn, u, lam0, order):  # Taylor coefficients of fn(s u, lam0 s^2) in s
        _, ds = jet.jet(lambda s: fn(s * u, lam0 * s**2), (0.0,), ((1.0,) + (0.0,) * (order - 1),))
        return [d / np.prod(np.arange(1, n + 2)) for n, d in enumerate(ds)]

    def expect(fn, lam0, n):
        """E_x of the s^n coefficient of fn(s x, lam0 s^2), x ~ N(0, diag(1/W)) (n = 2 or 4).

        That coefficient is an even polynomial in x: a quartic A (n = 4), a quadratic B and a
        constant C, separated by evaluating at x = 0, u, 2u; E B = sum_p B(sigma_p e_p), and
        E A by polarisation, 3 sum_p A(e_p) + 6 sum_{p<q} A_ppqq."""
        c = lambda u: coefficients(fn, u, lam0, n)[n - 1]  # noqa: E731
        c0 = c(jnp.zeros(p))
        c1, c2 = jax.vmap(c)(dirs), jax.vmap(c)(2 * dirs)
        if n == 2:
            return c0 + jnp.sum(c1[:p] - c0, axis=0)
        quart = (c2 - 4 * c1 + 3 * c0) / 12  # A(u)
        quad = c1 - c0 - quart  # B(u)
        single, k = quart[:p], len(iu)
        mixed = (quart[p : p + k] + quart[p + k :] - 2 * single[iu] - 2 * single[ju]) / 12.0  # A_ppqq
        return c0 + jnp.sum(quad[:p], axis=0) + 3 * jnp.sum(single, axis=0) + 6 * jnp.sum(mixed, axis=0)

    bias_at_mode = lambda x, lam: first_order(mode(x, lam))  # noqa: E731
    first_mle, first_map = expect(mode, 0.0, 2), expect(mode, 1.0, 2)
    second_mle, second_map = expect(mode, 0.0, 4), expect(mode, 1.0, 4)
    bob_mle, bob_map = expect(bias_at_mode, 0.0, 2)[0], expect(bias_at_mode, 1.0, 2)[1]
    return {
        "first_order": first_mle,
        "prior": first_map - first_mle,
        "intrinsic": second_mle,
        "intrinsic_prior": second_map - second_mle,
        "bias_on_bias": bob_mle,
        "bias_on_bias_prior": bob_map - bob_mle,
    }


@pytest.mark.parametrize("theta0", [(0.2, -0.1), pytest.param((-0.4, 0.3), marks=pytest.mark.slow)])
def test_two_parameters_match_the_implicit_function_oracle(theta0):
    # the oracle runs eagerly: compiling its nested Taylor-mode program costs more than running it
    theta0 = jnp.asarray(theta0)
    want = _oracle(theta0)
    got = multivariate_second_order(_toy_model, {"t": theta0}, noise_sigma=1.0 / jnp.sqrt(W))
    for name, value in want.items():
        assert np.all(np.abs(np.asarray(value)) > 1e-4), name  # every term is really there
        np.testing.assert_allclose(getattr(got, name), value, rtol=1e-8, atol=1e-12, err_msg=name)
    # and the MLE's series (no prior) is the prior-free part
    mle = multivariate_second_order(_toy_model, {"t": theta0}, noise_sigma=1.0 / jnp.sqrt(W), prior=False)
    np.testing.assert_allclose(mle.intrinsic, want["intrinsic"], rtol=1e-8)
    np.testing.assert_allclose(mle.intrinsic_prior, 0.0, atol=1e-14)


@pytest.mark.parametrize("free", ["e", pytest.param("all", marks=pytest.mark.slow)])
def test_reduced_noise_span_equals_the_full_span(free):
    """The expectation over the span of the |A| <= 2 columns (Z3, Z4 by their conditional means;
    D = 5 for k = 2, 27 for k = 6) equals the rule over every column (D = 14; D = P = 100 for
    k = 6): each term of delta_4 holds at most one Z3 or Z4 factor. Galaxy mean (P = 100 > D),
    Student-t-like prior with non-zero third derivatives, so the prior cross-terms are in."""
    from numpyro_shapes.expansion import expected_mode_series, noise_dimension

    sig = float(sims.noise_sigma_for_snr(20.0))
    if free == "e":
        truth, kw = {"e": E0}, dict(flux=FLUX, free="e")
    else:
        truth = {"centroid": jnp.array([0.1, -0.05]), "e": E0, "flux": jnp.asarray(FLUX), "size": jnp.asarray(1.2)}
        kw = dict(size=dist.LogNormal(jnp.log(1.2), 1.0), flux=dist.Normal(FLUX, 10 * FLUX),
                  centroid=dist.Normal(jnp.zeros(2), 2.0).to_event(1), free="e")
    flat0, unravel = ravel_pytree(truth)
    mean = lambda f: observation_site(galaxy_model, unravel(f), noise_sigma=sig, **kw)[0].ravel()  # noqa: E731
    lp = lambda t: -2.0 * jnp.sum(jnp.log1p((t - 0.1) ** 2 / 3))  # noqa: E731
    derivs = jax.jit(lambda f: tuple(_nth(mean, m)(f) for m in range(1, 5)))(flat0)
    ell = tuple(_nth(lp, m)(flat0) for m in range(1, 4))
    weight = jnp.full(derivs[0].shape[0], 1.0 / sig**2)
    k = flat0.shape[0]
    assert noise_dimension(weight.shape[0], k) < noise_dimension(weight.shape[0], k, 4)  # really reduced
    reduced = jax.jit(lambda d, l: expected_mode_series(d, weight, l))(derivs, ell)
    full = jax.jit(lambda d, l: expected_mode_series(d, weight, l, span_order=4))(derivs, ell)
    for a, b in zip(reduced, full):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-14 * float(jnp.max(jnp.abs(b))))
    # and the single-series (flat prior) path is the prior-free part
    mle = jax.jit(lambda d, l: expected_mode_series(d, weight, l, has_prior=False))(derivs, ell)
    scale = float(jnp.max(jnp.abs(full.second_noise)))
    np.testing.assert_allclose(mle.second_noise, full.second_noise, rtol=1e-9, atol=1e-12 * scale)
    np.testing.assert_allclose(mle.first_total, full.first_noise, rtol=1e-9, atol=1e-12 * scale)
    assert np.all(np.abs(np.asarray(full.second_total - full.second_noise)) > 0)  # the prior is in


def test_terms_scale_as_powers_of_the_noise():
    p = {"t": jnp.array([0.2, -0.1])}
    a = multivariate_second_order(_toy_model, p, noise_sigma=1.0 / jnp.sqrt(W), prior=False)
    b = multivariate_second_order(_toy_model, p, noise_sigma=0.5 / jnp.sqrt(W), prior=False)
    np.testing.assert_allclose(b.first_order, a.first_order / 4, rtol=1e-10)
    np.testing.assert_allclose(b.intrinsic, a.intrinsic / 16, rtol=1e-10)
    np.testing.assert_allclose(b.bias_on_bias, a.bias_on_bias / 16, rtol=1e-10)


# --------------------------------------------------------------------------------------
# Monte Carlo on the paper's galaxy, both components free (and the 6-parameter model)
# --------------------------------------------------------------------------------------


def _quadratic_control_variate(model, truth: dict, noise, sigma, **model_kw):
    r"""$\delta_2(r) - b^{(1)}$ per stamp: the exact quadratic term of the MLE's noise series.

    $\delta_1 = F^{-1}Z_1$, $\delta_2 = F^{-1}[Z_2\delta_1 - C_2(\delta_1, \delta_1)]$ with
    $Z_{1,j} = \sum_p r_p\mu_{p,j}/\sigma^2$, $Z_{2,ja} = \sum_p r_p\mu_{p,ja}/\sigma^2$,
    $C_{2,jab} = \sum_p(\tfrac12\mu_{p,ab}\mu_{p,j} + \mu_{p,a}\mu_{p,jb})/\sigma^2$, written here
    from the definitions; its mean over Gaussian noise is $b^{(1)}$ exactly (``noise_bias``), so
    subtracting $\delta_2 - b^{(1)}$ from each pair mean changes no expectation and removes the
    leading fluctuation."""
    from numpyro_shapes.bias import noise_bias

    flat0, unravel = ravel_pytree(truth)
    kw = dict(model_kw, noise_sigma=sigma)
    mean = lambda f: observation_site(model, unravel(f), **kw)[0].ravel()  # noqa: E731
    m1, m2 = jax.jacfwd(mean)(flat0), jax.jacfwd(jax.jacfwd(mean))(flat0)
    w = 1.0 / sigma**2
    f = w * m1.T @ m1
    fi = jnp.linalg.inv(f)
    c2 = w * (0.5 * jnp.einsum("pab,pj->jab", m2, m1) + jnp.einsum("pa,pjb->jab", m1, m2))
    r = noise.reshape(noise.shape[0], -1)
    z1, z2 = w * r @ m1, w * jnp.einsum("np,pja->nja", r, m2)
    d1 = z1 @ fi.T
    d2 = (jnp.einsum("nja,na->nj", z2, d1) - jnp.einsum("jab,na,nb->nj", c2, d1, d1)) @ fi.T
    b1 = noise_bias(model, truth, **kw).first_order
    return np.asarray(d2 - b1)


def _antithetic(key, snr, n_pairs, **stamp_kw):
    st = sims.noisy_stamps(key, jnp.tile(E0, (n_pairs, 1)), snr=snr, **stamp_kw)
    clean = sims.noiseless_stamps(E0, **stamp_kw).image[0]
    noise = st.image - clean
    return jnp.concatenate([clean + noise, clean - noise]), noise, float(st.noise_sigma)


def _pair_stats(x, truth, cv, ok):
    """Mean and standard error of the pair-averaged error minus the control variate."""
    n = cv.shape[0]
    x = np.asarray(x)
    d = ((x[:n] + x[n:]) / 2 - truth - cv)[ok]
    return d.mean(axis=0), d.std(axis=0, ddof=1) / np.sqrt(d.shape[0])


# Slow (73 s in the default run): the default run proves the 2-D second order exactly against
# the implicit-function oracle (above), checks the transform term by term in
# test_bias.py::test_correct_flags_failed_fits, and keeps the 1-D second-order Monte Carlo
# (test_bias_second_order.py).
@pytest.mark.slow
@pytest.mark.parametrize("n_pairs", [800, 6000])
def test_mc_two_component_mle_at_snr_20_second_order_removes_the_first_order_residual(key, n_pairs):
    """Issue 9's check: 2-D MLE at e = (0.3, 0), nu = 20, corrected to first and second order.

    The first-order corrected e1 keeps the predicted residual b2 - b1[b1] (about -6.5e-4); the
    second-order corrected one is consistent with zero or at least 3x smaller. (2000 pairs,
    seed 20: raw -3.71e-3 ± 5e-5, first order -6.2e-4 ± 5e-5, second order -4.9e-5 ± 4.8e-5.)"""
    from numpyro_shapes.fit import fit_map

    kw = dict(flux=FLUX, free="e")
    images, noise, sigma = _antithetic(jax.random.fold_in(key, 20), 20.0, n_pairs)
    fit = fit_map(galaxy_model, images, noise_sigma=sigma, method="fast", **kw)
    c2 = correct(fit, order=2)  # its terms at the estimate include the first-order ones
    first_corrected = c2.raw - c2.second.first_total
    ok = np.asarray(c2.valid[:n_pairs] & c2.valid[n_pairs:])
    assert ok.mean() == 1.0  # every fit converged at nu = 20
    cv = _quadratic_control_variate(galaxy_model, {"e": E0}, noise, sigma, **kw)
    t = multivariate_second_order(galaxy_model, {"e": E0}, noise_sigma=sigma, **kw)
    raw, raw_se = _pair_stats(c2.raw, np.asarray(E0), cv, ok)
    one, one_se = _pair_stats(first_corrected, np.asarray(E0), cv, ok)
    two, two_se = _pair_stats(c2.estimate, np.asarray(E0), cv, ok)
    print(f"nu=20 2-D MLE e1: raw {raw[0]:.2e}±{raw_se[0]:.1e} (b1+b2 {float(t.first_order[0] + t.intrinsic[0]):.2e}); "
          f"1st {one[0]:.2e}±{one_se[0]:.1e} (b2-b1[b1] {float(t.residual_first_corrected[0]):.2e}); 2nd {two[0]:.2e}±{two_se[0]:.1e}")
    np.testing.assert_array_less(np.abs(raw - np.asarray(t.first_order + t.intrinsic)), 4 * raw_se)
    np.testing.assert_array_less(np.abs(one - np.asarray(t.residual_first_corrected)), 4 * one_se)
    assert abs(one[0]) > 5 * one_se[0]  # the first-order residual is really there
    assert abs(two[0]) < 3 * two_se[0] or abs(two[0]) + 3 * two_se[0] < abs(one[0]) / 3
    assert abs(two[1]) < 4 * two_se[1]  # e2: zero by symmetry, before and after
    for i in (0, n_pairs):  # correct(order=2) is the multivariate transform at the estimate
        ti = multivariate_second_order(galaxy_model, {"e": fit.flat[i]}, noise_sigma=sigma, **kw)
        np.testing.assert_allclose(c2.estimate[i], fit.flat[i] - ti.correction, rtol=1e-12)
        np.testing.assert_allclose(c2.noise[i], ti.first_order, rtol=1e-12)


@pytest.mark.slow
def test_mc_six_parameters_match_the_second_order_predictions(key):
    """e, size, flux, centroid free (broad priors) at nu = 40: per component, the raw mean error
    is b1 + b2 and the first-order corrected one is b2 - b1[b1] (prior parts included), within
    4 sigma; the flux and size biases are detected. (At nu = 20 the first-order corrected e1
    misses its prediction: below nu_min for e1 in this model; docs/beyond_paper.md.)"""
    from numpyro_shapes.fit import fit_map

    n_pairs = 1500
    kw = dict(size=dist.LogNormal(jnp.log(1.2), 1.0), flux=dist.Normal(FLUX, 10 * FLUX),
              centroid=dist.Normal(jnp.zeros(2), 2.0).to_event(1), free="e")
    truth = {"centroid": jnp.zeros(2), "e": E0, "flux": jnp.asarray(FLUX), "size": jnp.asarray(1.2)}
    images, noise, sigma = _antithetic(jax.random.fold_in(key, 6), 40.0, n_pairs)
    fit = fit_map(galaxy_model, images, noise_sigma=sigma, method="fast", **kw)
    c1 = correct(fit, order=1)
    ok = np.asarray(c1.valid[:n_pairs] & c1.valid[n_pairs:])
    assert ok.mean() > 0.999
    cv = _quadratic_control_variate(galaxy_model, truth, noise, sigma, **kw)
    t = multivariate_second_order(galaxy_model, truth, noise_sigma=sigma, **kw)
    flat = np.asarray(ravel_pytree(truth)[0])
    raw, raw_se = _pair_stats(c1.raw, flat, cv, ok)
    one, one_se = _pair_stats(c1.estimate, flat, cv, ok)
    print(dict(zip(fit.spec.flat_names, zip(raw, raw_se, np.asarray(t.first_total + t.second_total)))))
    np.testing.assert_array_less(np.abs(raw - np.asarray(t.first_total + t.second_total)), 4 * raw_se)
    np.testing.assert_array_less(np.abs(one - np.asarray(t.residual_first_corrected)), 4 * one_se)
    i_flux, i_size = fit.spec.flat_names.index("flux"), fit.spec.flat_names.index("size")
    assert abs(raw[i_flux]) > 5 * raw_se[i_flux] and abs(raw[i_size]) > 5 * raw_se[i_size]
