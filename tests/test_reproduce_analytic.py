"""Stage ``reproduce.analytic``: the pieces its curves and claims are made of.

The end-to-end tiny run (compute -> figures -> claims) is tested in ``tests/test_reproduce.py``.
Here: the 1Dm derivative against central differences through the exact lensing, its S/N
homogeneity (nu^-2, nu^-4), its first-order part against the independent first-order route
(``noise_bias``; and, marked slow, ``shear.predicted_bias`` with ``galaxy_bias_fn``), the printed-formula evaluator against
``second_order_gaussian``, and the quadrature rules. One compilation of the stage's evaluator.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from numpyro_shapes import EllipticityPrior1D, galaxy_model, shear, sims
from numpyro_shapes.bias import noise_bias, second_order_gaussian
from numpyro_shapes.render import flux_from_peak
from numpyro_shapes.reproduce import analytic

#: One worker runs this module and the session's tiny reproduction: the evaluator and the
#: derivative programs it is built from are traced once per process (JAX caches the traced
#: inner functions), not again in a second worker.
pytestmark = pytest.mark.xdist_group("tiny_reproduction")

SIGMA10 = float(sims.noise_sigma_for_snr(10.0))
X = np.array([-0.45, 0.1, 0.3, 0.62, 0.85])  # includes the pixel-dominated regime


@pytest.fixture(scope="module")
def evaluator():
    return analytic._evaluator("pix", "e1", with_shear=True)


def _vec(t):
    return analytic._term_matrix(t)


def test_shear_derivative_matches_central_differences_through_lens(evaluator):
    t0, dt = evaluator(jnp.asarray(X), SIGMA10)
    h = 1e-5
    lensed = lambda g: np.asarray(shear.lens(jnp.stack([jnp.asarray(X), jnp.zeros(len(X))], -1), jnp.array([g, 0.0]))[:, 0])  # noqa: E731
    tp, _ = evaluator(jnp.asarray(lensed(h)), SIGMA10)
    tm, _ = evaluator(jnp.asarray(lensed(-h)), SIGMA10)
    fd = (_vec(tp) - _vec(tm)) / (2 * h)
    d = np.asarray(dt)
    np.testing.assert_allclose(d, fd, rtol=1e-6, atol=1e-8 * np.max(np.abs(d)))
    assert np.all(np.abs(d) > 0)  # every term responds to the shear
    # the primal at g = 0 is the term at the true e1 itself (lens(e, 0) = e)
    tx, _ = evaluator(jnp.asarray(lensed(0.0)), SIGMA10)
    np.testing.assert_allclose(_vec(tx), _vec(t0), rtol=1e-14)


def test_terms_and_their_shear_response_scale_as_nu_minus_2_and_minus_4(evaluator):
    t1, d1 = evaluator(jnp.asarray(X), SIGMA10)
    t2, d2 = evaluator(jnp.asarray(X), 2.0 * SIGMA10)  # S/N halved
    power = np.array([2, 2, 4, 4, 4, 4])  # TERM_NAMES
    np.testing.assert_allclose(_vec(t2) / _vec(t1), np.broadcast_to(2.0**power, (len(X), 6)), rtol=1e-11)
    np.testing.assert_allclose(np.asarray(d2) / np.asarray(d1), np.broadcast_to(2.0**power, (len(X), 6)), rtol=1e-11)
    # hence m(nu) = coef(10) (10/nu)^2 or ^4, as compute() scales it; and the crossing S/N
    w = np.full(len(X), 1.0 / len(X))
    c1, c2 = analytic._m_coefficients(np.asarray(d1), w, 1.8), analytic._m_coefficients(np.asarray(d2), w, 1.8)
    for est in analytic.ESTIMATORS:
        np.testing.assert_allclose(c2[est] / c1[est], [4.0, 16.0, 16.0], rtol=1e-11)
        nu_x = analytic.crossing_snr(c1[est][0], c1[est][2])  # |m2| = |m1| there
        np.testing.assert_allclose(abs(c1[est][2]) * (10 / nu_x) ** 4, abs(c1[est][0]) * (10 / nu_x) ** 2, rtol=1e-12)


def test_first_order_terms_match_the_first_order_engine(evaluator):
    """b1 and the prior shift of the second-order engine (Taylor mode) = noise_bias (jacfwd/hessian closed form)."""
    t, _ = evaluator(jnp.asarray(X), SIGMA10)
    prior = EllipticityPrior1D(analytic.SIGMA_E)

    def first(x):
        e = jnp.stack([x, 0.0 * x])
        b = noise_bias(galaxy_model, {"e1": x}, noise_sigma=SIGMA10, flux=flux_from_peak(e, 1.2), free="e1", e_fixed=e,
                       prior=prior)
        return b.first_order[0], b.prior[0]

    b1, bp = jax.jit(jax.vmap(first))(jnp.asarray(X))
    np.testing.assert_allclose(np.asarray(t.first_order), np.asarray(b1), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(t.prior), np.asarray(bp), rtol=1e-10)


@pytest.mark.slow
def test_first_order_m_matches_predicted_bias_of_the_first_order_route(evaluator):
    """m from d/dg of the second-order engine's b1 (+ prior) = shear.predicted_bias(galaxy_bias_fn) (MLE and MAP)."""
    x, w = analytic.quadrature_truncated(analytic.SIGMA_E, 24, 0.9)
    _, dt = evaluator(jnp.asarray(x), SIGMA10)
    resp = float(shear.responsivity_1d(analytic.SIGMA_E))
    ours = analytic._m_coefficients(np.asarray(dt), w, resp)
    nodes = jnp.stack([jnp.asarray(x), jnp.zeros(len(x))], -1)
    prior = EllipticityPrior1D(analytic.SIGMA_E)
    for est, terms in (("mle", "noise"), ("map", "total")):
        fn = shear.galaxy_bias_fn(SIGMA10, free="e1", prior=prior, terms=terms)
        pred = shear.predicted_bias(fn, nodes, resp, weights=jnp.asarray(w))
        np.testing.assert_allclose(ours[est][0], pred.m[0, 0], rtol=1e-9)


def test_printed_forms_reduce_to_ours_with_the_corrected_sign_and_coefficient(evaluator):
    t, _ = evaluator(jnp.asarray(X), SIGMA10)
    ours = second_order_gaussian(t.sums, jnp.moveaxis(t.log_prior_derivs, -1, 0))
    right = analytic.printed_terms(t.sums, t.log_prior_derivs, p_coefficient=0.25, k_sign=-1.0)
    for k in ("intrinsic", "bias_on_bias", "intrinsic_prior", "bias_on_bias_prior"):
        np.testing.assert_allclose(right[k], np.asarray(getattr(ours, k)), rtol=1e-10, err_msg=k)
        np.testing.assert_allclose(right[k], np.asarray(getattr(t, k)), rtol=1e-10, err_msg=k)
    printed = analytic.printed_terms(t.sums, t.log_prior_derivs, p_coefficient=1.0, k_sign=-1.0)
    assert np.all(np.abs(printed["intrinsic_prior"] / np.asarray(t.intrinsic_prior) - 1) > 1e-3)
    np.testing.assert_allclose(printed["bias_on_bias_prior"], np.asarray(t.bias_on_bias_prior), rtol=1e-10)
    flipped = analytic.printed_terms(t.sums, t.log_prior_derivs, p_coefficient=0.25, k_sign=+1.0)
    assert np.all(np.abs(flipped["intrinsic"] / np.asarray(t.intrinsic) - 1) > 1e-3)


def test_quadrature_rules():
    # cut at 1: the same rule as shear.prior_quadrature_1d
    x, w = analytic.quadrature_truncated(0.3, 64, 1.0)
    nodes, wr = shear.prior_quadrature_1d(0.3, 64)
    np.testing.assert_allclose(x, np.asarray(nodes[:, 0]), rtol=1e-14)
    np.testing.assert_allclose(w, np.asarray(wr), rtol=1e-12)
    # truncated rule: <x^2> over |x| <= 0.98 is the prior's variance up to the (tiny) cut tail
    x, w = analytic.quadrature_truncated(0.3, 96, 0.98)
    var = float(EllipticityPrior1D(0.3).variance)
    np.testing.assert_allclose(np.sum(w * x**2), var, rtol=1e-4)
    np.testing.assert_allclose(np.sum(w), 1.0, rtol=1e-14)
    np.testing.assert_allclose(np.sum(w * x), 0.0, atol=1e-15)
    # exact for polynomials times the density: <x^4> by 96 and 128 nodes agree to rounding
    x2, w2 = analytic.quadrature_truncated(0.3, 128, 0.98)
    np.testing.assert_allclose(np.sum(w * x**4), np.sum(w2 * x2**4), rtol=1e-12)
