"""Simulations: the paper's setup, noise at a given S/N, rings, populations, lensing."""

import galsim
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from numpyro_shapes import sims
from numpyro_shapes.distributions import EllipticityPrior, EllipticityPrior1D
from numpyro_shapes.errors import ShapesShapeError, ShapesValueError
from numpyro_shapes.render import gaussian_image, peak_from_flux


def test_paper_setup_values():
    p = sims.PAPER
    assert p.shape == (10, 10) and p.size == 1.2 and p.peak == 1.0 and p.e_ref == (0.3, 0.0)
    # S_T = 2π sqrt(det Q) I0 with det Q = r^4/4 (1 - |e|^2)
    np.testing.assert_allclose(p.flux(jnp.array([0.3, 0.0])), 2 * np.pi * np.sqrt(1.2**4 / 4 * 0.91))


def test_noise_sigma_matches_snr_definition():
    ref = gaussian_image(jnp.array([0.3, 0.0]), 1.2, sims.PAPER.flux(jnp.array([0.3, 0.0])))
    for nu in (5.0, 10.0, 40.0):
        sigma = sims.noise_sigma_for_snr(nu)
        np.testing.assert_allclose(jnp.sqrt(jnp.sum(ref**2)) / sigma, nu, rtol=1e-12)
        np.testing.assert_allclose(sims.snr_for_noise_sigma(sigma), nu, rtol=1e-12)


def test_noiseless_stamps_follow_peak_rule_and_match_renderer():
    e = jnp.array([[0.3, 0.0], [0.0, -0.5], [0.6, 0.6]])
    st = sims.noiseless_stamps(e)
    assert st.image.shape == (3, 10, 10)
    np.testing.assert_allclose(peak_from_flux(e, st.size, st.flux), 1.0, rtol=1e-14)
    for k in range(3):
        np.testing.assert_allclose(st.image[k], gaussian_image(e[k], 1.2, st.flux[k]), atol=1e-14)


def test_noisy_stamps_noise_level_and_reproducibility(key):
    e = jnp.tile(jnp.array([0.2, -0.1]), (400, 1))
    st = sims.noisy_stamps(key, e, snr=20.0)
    clean = sims.noiseless_stamps(e)
    resid = np.asarray(st.image - clean.image).ravel()
    sigma = float(st.noise_sigma)
    # Sample variance vs sigma^2 in units of its standard error sqrt(2/N) sigma^2.
    n = resid.size
    z = (resid.var() - sigma**2) / (np.sqrt(2.0 / n) * sigma**2)
    assert abs(z) < 5
    assert abs(resid.mean()) < 5 * sigma / np.sqrt(n)
    again = sims.noisy_stamps(key, e, snr=20.0)
    np.testing.assert_array_equal(st.image, again.image)
    other = sims.noisy_stamps(jax.random.split(key)[0], e, snr=20.0)
    assert not np.allclose(st.image, other.image)


def test_ring_and_rotated_pairs():
    r = sims.ring(8, 0.3)
    np.testing.assert_allclose(jnp.linalg.norm(r, axis=-1), 0.3, rtol=1e-14)
    np.testing.assert_allclose(r.sum(0), 0.0, atol=1e-14)
    angles = np.sort(np.mod(0.5 * np.arctan2(r[:, 1], r[:, 0]), np.pi))
    np.testing.assert_allclose(np.diff(angles), np.pi / 8, atol=1e-12)
    # even ring contains each galaxy's 90-degree partner -e
    for k in range(4):
        np.testing.assert_allclose(r[k + 4], -r[k], atol=1e-14)
    p = sims.rotated_pairs(r[:3])
    assert p.shape == (6, 2)
    np.testing.assert_allclose(p[1::2], -p[0::2])


def test_population_moments(key):
    n = 20000
    e = sims.population(key, n, 0.3)
    m2 = np.asarray(jnp.sum(e**2, -1))
    target = float(EllipticityPrior(0.3).mean_sq_modulus)
    assert abs(m2.mean() - target) < 4 * m2.std() / np.sqrt(n)
    e1 = sims.population(key, n, 0.3, component="e1")
    np.testing.assert_array_equal(e1[:, 1], 0.0)
    v = np.asarray(e1[:, 0]) ** 2
    assert abs(v.mean() - float(EllipticityPrior1D(0.3).variance)) < 4 * v.std() / np.sqrt(n)


def test_apply_shear_matches_galsim():
    e_s = sims.ring(6, 0.3)
    out = np.asarray(sims.apply_shear(e_s, (0.01, -0.02)))
    for k in range(6):
        s = galsim.Shear(g1=0.01, g2=-0.02) + galsim.Shear(e1=float(e_s[k, 0]), e2=float(e_s[k, 1]))
        np.testing.assert_allclose(out[k], [s.e1, s.e2], atol=1e-12)


def test_sims_errors(key):
    with pytest.raises(ShapesValueError, match="snr"):
        sims.noisy_stamps(key, jnp.zeros(2), snr=-1.0)
    with pytest.raises(ShapesValueError, match="exactly one"):
        sims.noisy_stamps(key, jnp.zeros(2))
    with pytest.raises(ShapesValueError, match=r"\|e\| < 1"):
        sims.noiseless_stamps(jnp.array([[1.0, 0.0]]))
    with pytest.raises(ShapesShapeError, match="e must be"):
        sims.noiseless_stamps(jnp.zeros((2, 3)))
    with pytest.raises(ShapesValueError, match="n must"):
        sims.ring(1, 0.3)
    with pytest.raises(ShapesValueError, match="e_mod"):
        sims.ring(4, 1.0)
    with pytest.raises(ShapesValueError, match="sigma_e"):
        sims.population(key, 4, 0.0)
    with pytest.raises(ShapesValueError, match="g must"):
        sims.apply_shear(jnp.zeros((2, 2)), (1.5, 0.0))
