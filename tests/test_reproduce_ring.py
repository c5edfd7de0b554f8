"""The ring stage's own pieces: stamps, bias evaluator, prediction, statistics, verdict rules.

The end-to-end tiny run (tests/test_reproduce.py) exercises compute/figures/claims.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import numpyro_shapes as ns
from numpyro_shapes import bias, shear, sims
from numpyro_shapes.fit import FitSpec, MapFit
from numpyro_shapes.models import galaxy_model
from numpyro_shapes.reproduce import ring
from numpyro_shapes.reproduce._common import MODES


def test_paired_units_layout():
    e = ring.ring_base(3)
    noise = jax.random.normal(jax.random.PRNGKey(0), (3, 10, 10))
    es, nz = ring.paired_units(e, noise)
    assert es.shape == (12, 2) and nz.shape == (12, 10, 10)
    np.testing.assert_array_equal(es[1::4], e)
    np.testing.assert_array_equal(es[2::4], -e)
    np.testing.assert_array_equal(nz[1::4], -noise)
    np.testing.assert_array_equal(nz[2::4], jnp.rot90(noise, axes=(-2, -1)))
    # the full ring: base angles in [0°, 90°) plus their 90° partners, evenly spaced, mean zero
    np.testing.assert_allclose(jnp.linalg.norm(es, axis=-1), ring.E_MOD, rtol=1e-14)
    np.testing.assert_allclose(jnp.mean(es, axis=0), 0.0, atol=1e-15)


def test_compiled_stamps_match_reference_path():
    """The jitted stamp maker equals sims.noiseless_stamps + noise, rescaled to FLUX0."""
    key = jax.random.PRNGKey(3)
    base = ring.ring_base(4)
    sigma = float(sims.noise_sigma_for_snr(20.0))
    img, sig, e_true = ring._stamp_maker()(key, base, sigma)
    noise = jax.random.normal(key, (4,) + sims.PAPER.shape)
    img_ref, sig_ref, e_ref = ring.unit_stamps(base, noise, sigma)
    np.testing.assert_allclose(e_true, e_ref, rtol=0, atol=1e-15)
    np.testing.assert_allclose(sig, sig_ref, rtol=1e-14)
    np.testing.assert_allclose(img, img_ref, rtol=0, atol=1e-12)
    # rescaled: every stamp's noise-free flux is FLUX0, its noise sigma*FLUX0/S_T(e)
    np.testing.assert_allclose(sig, sigma * ring.FLUX0 / sims.PAPER.flux(e_true), rtol=1e-14)


def test_bias_evaluator_is_correct_and_galaxy_bias_fn():
    """Same numbers as bias.correct on a MapFit of these fits, and as shear.galaxy_bias_fn at the true flux."""
    prior_sigma = 0.3
    prior = ns.EllipticityPrior(prior_sigma)
    fn = ring.bias_evaluator(prior_sigma)
    assert ring.bias_evaluator(prior_sigma) is fn  # cached: one compilation per estimator
    e = jnp.array([[0.3, 0.0], [-0.1, 0.25], [0.05, -0.28], [0.2, 0.2]])
    sig = jnp.array([0.03, 0.05, 0.08, 0.04])
    b = np.asarray(fn(e, sig))
    n = e.shape[0]
    spec = FitSpec(model=galaxy_model, model_kwargs=dict(flux=ring.FLUX0, prior=prior, free="e"), names=("e",), shapes=((2,),))
    z = jnp.zeros(n)
    fit = MapFit({"e": e}, e, z, z, z, jnp.zeros((n, 2, 2)), z.astype(int), z.astype(int), z.astype(jnp.int32),
                 jnp.broadcast_to(sig[:, None, None], (n,) + sims.PAPER.shape), spec)
    cor = bias.correct(fit, order=1)
    np.testing.assert_allclose(e - b, cor.estimate, rtol=0, atol=1e-14)
    # flux/noise invariance: the paper's galaxy at its own flux S_T(e) with noise sigma_n
    sigma_n = 0.05
    for k in range(n):
        want = shear.galaxy_bias_fn(sigma_n, prior=prior)(e[k])
        got = fn(e[k : k + 1], jnp.array([sigma_n * ring.FLUX0 / float(sims.PAPER.flux(e[k]))]))[0]
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-16)


def test_prediction_matches_predicted_bias_and_scales_as_sigma2():
    prior_sigma, n_angles = 0.3, 8
    m1, c1 = ring.predicted_bias_unit(prior_sigma, n_angles=n_angles, chunk=4)  # the shape compiled above
    sigma = float(sims.noise_sigma_for_snr(30.0))
    want = shear.predicted_bias(shear.galaxy_bias_fn(sigma, prior=ns.EllipticityPrior(prior_sigma)),
                                sims.ring(n_angles, ring.E_MOD), shear.responsivity_ring(ring.E_MOD))
    np.testing.assert_allclose(sigma**2 * m1, want.m, rtol=1e-6, atol=1e-9 * abs(float(want.m[0, 0])))
    np.testing.assert_allclose(sigma**2 * c1, want.c, atol=1e-12)
    assert m1[0, 0] < 0  # the MAP shrinks: a large negative m11


def test_unit_m_matches_multiplicative_bias():
    rng = np.random.default_rng(1)
    u = 50
    e_true = np.asarray(shear.lens(ring.paired_units(ring.ring_base(u), jnp.zeros((u, 2, 2)))[0], jnp.asarray(ring.SHEAR)))
    cat = e_true + 0.01 * rng.standard_normal(e_true.shape) + 3e-4
    valid = np.ones(u, bool)
    valid[[3, 17]] = False
    r = shear.responsivity_ring(ring.E_MOD)
    sb = shear.multiplicative_bias(np.array([ring.SHEAR]), jnp.where(jnp.asarray(valid.repeat(4))[:, None], cat, 0.0), r,
                                   valid=valid.repeat(4), reference=e_true, group_size=4)
    um = ring.unit_m(cat, e_true)[valid]
    np.testing.assert_allclose(um.mean(axis=0), np.asarray(sb.m[:, 0] - sb.m_ref[:, 0]), rtol=1e-10)
    np.testing.assert_allclose(um.std(axis=0, ddof=1) / np.sqrt(valid.sum()), np.asarray(sb.dm_err[:, 0]), rtol=1e-10)


def test_ratio_of_means():
    rng = np.random.default_rng(2)
    a = rng.normal(1.0, 0.3, 400)
    f, fe = ring.ratio_of_means(a, np.full(400, 2.0))  # constant denominator: SE(a)/2 exactly
    assert f == pytest.approx(a.mean() / 2.0, rel=1e-14)
    assert fe == pytest.approx(a.std(ddof=1) / np.sqrt(400) / 2.0, rel=1e-12)
    f, fe = ring.ratio_of_means(3.0 * a, a)  # perfectly correlated: exactly 3, no error
    assert f == pytest.approx(3.0, rel=1e-14) and fe < 1e-12


def test_prob_within():
    assert ring.prob_within(0.0, 2e-3, 2e-3) == pytest.approx(math.erf(1 / math.sqrt(2)), rel=1e-12)
    assert ring.prob_within(-2e-3, 1e-9, 2e-3) == pytest.approx(0.5, abs=1e-6)
    assert math.isnan(ring.prob_within(0.0, 0.0))


@pytest.mark.parametrize(
    "m_raw, err_raw, d, err_d, reduces",
    [
        (-3e-3, 5e-4, 2e-3, 1e-4, "agrees"),  # toward zero, no overshoot
        (-3e-3, 5e-4, -1e-3, 1e-4, "disagrees"),  # away from zero
        (-3e-3, 5e-4, 1e-2, 1e-4, "disagrees"),  # overshoots past +3e-3
        (-3e-3, 5e-4, 5.9e-3, 1e-4, "inconclusive"),  # overshoot not resolved
        (-3e-4, 5e-4, 2e-4, 1e-5, "inconclusive"),  # sign of the raw bias unresolved
    ],
)
def test_change_in_abs_bias(m_raw, err_raw, d, err_d, reduces):
    ch = ring.change_in_abs_bias(m_raw, err_raw, d, err_d)
    assert ch["reduces"] == reduces
    assert ch["increases"] == {"agrees": "disagrees", "disagrees": "agrees", "inconclusive": "inconclusive"}[reduces]
    if np.sign(m_raw + d) == np.sign(m_raw):  # no sign change: A is the reduction of |m| itself
        assert ch["A"] == pytest.approx(abs(m_raw) - abs(m_raw + d), rel=1e-12)


def test_chunk_size_fixed_across_snr():
    for mode in ("tiny", "quick", "full"):
        cfg = MODES[mode]
        c = ring._chunk_size(cfg)
        assert c % 8 == 0 and 8 <= c <= max(8, cfg.batch_size)
