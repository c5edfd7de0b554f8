"""Lensing of ellipticity: against GalSim's Shear composition and the matrix definition."""

import galsim
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from numpyro_shapes.shear import lens, unlens


def _cases(n=60, seed=1):
    rng = np.random.default_rng(seed)
    e_mod = rng.uniform(0, 0.95, n)
    phi = rng.uniform(0, 2 * np.pi, n)
    g_mod = rng.uniform(0, 0.3, n)
    psi = rng.uniform(0, 2 * np.pi, n)
    e_s = np.stack([e_mod * np.cos(phi), e_mod * np.sin(phi)], -1)
    g = np.stack([g_mod * np.cos(psi), g_mod * np.sin(psi)], -1)
    return e_s, g


def test_lens_matches_galsim_shear_composition():
    e_s, g = _cases()
    ours = np.asarray(lens(e_s, g))
    for k in range(len(e_s)):
        # Shear(g) + Shear(e_s): the source's distortion, then the lensing shear applied to it.
        s = galsim.Shear(g1=g[k, 0], g2=g[k, 1]) + galsim.Shear(e1=e_s[k, 0], e2=e_s[k, 1])
        np.testing.assert_allclose(ours[k], [s.e1, s.e2], rtol=0, atol=1e-12)


def _distortion_of(q):
    return np.array([q[0, 0] - q[1, 1], 2 * q[0, 1]]) / (q[0, 0] + q[1, 1])


def test_lens_matches_second_moment_transformation():
    """Q_image = A Q_source A^T with A = [[1+g1, g2],[g2, 1-g1]] (the inverse lensing Jacobian)."""
    e_s, g = _cases(seed=2)
    ours = np.asarray(lens(e_s, g))
    for k in range(len(e_s)):
        a, b = e_s[k]
        q_s = 0.5 * np.array([[1 + a, b], [b, 1 - a]])
        g1, g2 = g[k]
        A = np.array([[1 + g1, g2], [g2, 1 - g1]])
        np.testing.assert_allclose(ours[k], _distortion_of(A @ q_s @ A.T), atol=1e-13)


def test_unlens_inverts_lens_and_zero_shear_is_identity():
    e_s, g = _cases(seed=3)
    np.testing.assert_allclose(unlens(lens(e_s, g), g), e_s, atol=1e-13)
    np.testing.assert_allclose(lens(e_s, np.zeros(2)), e_s, atol=0)


def test_weak_shear_limit_matches_paper_first_order_form():
    """Aligned, real case: e ≈ e_s + 2g(1 - e_s^2) with error O(g^2)."""
    es = jnp.linspace(-0.9, 0.9, 19)
    for gval in (1e-3, 1e-4):
        e = lens(jnp.stack([es, 0 * es], -1), jnp.array([gval, 0.0]))
        err = jnp.max(jnp.abs(e[:, 0] - (es + 2 * gval * (1 - es**2))))
        assert err < 10 * gval**2
        assert err > 0.01 * gval**2  # the second-order term really is there
    np.testing.assert_allclose(e[:, 1], 0.0, atol=0)


def test_lens_jit_vmap_grad():
    e_s, g = _cases(n=8, seed=4)
    f = jax.jit(jax.vmap(lens))
    np.testing.assert_allclose(f(e_s, g), lens(e_s, g), rtol=1e-14)
    # d e1 / d g1 at e_s = 0, g = 0 is 2 (the responsivity of a round source).
    d = jax.jacfwd(lens, argnums=1)(jnp.zeros(2), jnp.zeros(2))
    np.testing.assert_allclose(d, 2 * np.eye(2), atol=1e-15)
