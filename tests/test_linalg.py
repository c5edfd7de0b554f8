"""``numpyro_shapes._linalg``: the closed-form 2 x 2 eigensolver and solves of the fast fit, against
LAPACK (numpy) on matrices of known spectrum, and the 2-free fit programs free of LAPACK calls."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import numpyro_shapes as ns
from numpyro_shapes import _xla
from numpyro_shapes._linalg import CLOSED_FORM_MAX, eigh, spd_inv, spd_solve

pytestmark = pytest.mark.xdist_group("fast_fits")


def _spectrum_matrices(k: int, rng, count: int = 24):
    """Symmetric matrices Q diag(w) Q^T with eigenvalues over 12 decades, both signs, a repeated
    pair in every third one, and the special cases of the closed form (diagonal; equal diagonal)."""
    for i in range(count):
        q, _ = np.linalg.qr(rng.normal(size=(k, k)))
        w = rng.choice([-1.0, 1.0], size=k) * 10.0 ** rng.uniform(-6, 6, size=k)
        if i % 3 == 0 and k > 1:
            w[1] = w[0]
        yield (q * w) @ q.T, w
    if k == 2:
        yield np.diag([3.0, -1e-9]), np.array([3.0, -1e-9])
        yield np.array([[2.0, 1e-3], [1e-3, 2.0]]), np.array([2.0 - 1e-3, 2.0 + 1e-3])


@pytest.mark.parametrize("k", [1, 2, 3, 6])
def test_eigh_matches_the_spectrum_to_rounding(k):
    rng = np.random.default_rng(k)
    mats = list(_spectrum_matrices(k, rng))
    a = np.stack([m for m, _ in mats])
    w, v = jax.jit(jax.vmap(eigh))(jnp.asarray(a))
    w, v = np.asarray(w), np.asarray(v)
    for (m, true), wi, vi in zip(mats, w, v):
        scale = np.abs(true).max()
        np.testing.assert_allclose(np.sort(wi), np.sort(true), rtol=0, atol=1e-13 * scale)
        np.testing.assert_allclose((vi * wi) @ vi.T, m, rtol=0, atol=1e-13 * scale)
        np.testing.assert_allclose(vi.T @ vi, np.eye(k), rtol=0, atol=1e-13)


def test_eigh_symmetrises_its_input_as_jnp_linalg_does():
    a = np.array([[2.0, 1.0], [0.5, 3.0]])
    w, _ = eigh(jnp.asarray(a))
    np.testing.assert_allclose(np.sort(np.asarray(w)), np.linalg.eigvalsh(0.5 * (a + a.T)), atol=1e-14)
    for f in (eigh, spd_inv):
        with pytest.raises(ValueError, match="one \\(k, k\\) matrix"):
            f(jnp.ones((2, 3)))


@pytest.mark.parametrize("k", [1, 2, 3])
def test_spd_solve_and_inverse_match_lapack(k):
    rng = np.random.default_rng(10 + k)
    for _ in range(20):
        m = rng.normal(size=(k, k))
        a = m @ m.T + 1e-4 * np.eye(k)
        b = rng.normal(size=(k, 2))
        cond = np.linalg.cond(a)
        x = np.asarray(spd_solve(jnp.asarray(a), jnp.asarray(b)))
        np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=0, atol=1e-14 * cond * np.abs(np.linalg.solve(a, b)).max())
        inv = np.linalg.inv(a)
        np.testing.assert_allclose(np.asarray(spd_inv(jnp.asarray(a))), inv, rtol=0, atol=1e-14 * cond * np.abs(inv).max())
    if k <= CLOSED_FORM_MAX:  # not positive definite: NaN, never a wrong number
        for bad in (-a, np.diag(np.r_[1.0, -np.ones(k - 1)]) if k > 1 else -np.eye(1)):
            assert np.all(np.isnan(np.asarray(spd_solve(jnp.asarray(bad), jnp.asarray(b)))))


def test_the_small_solvers_and_the_fast_fit_call_no_lapack():
    """Their 2 x 2 programs hold no LAPACK equation, and neither do the programs of a 2-free fast
    fit and of ``fit_and_correct`` (so on a deadlocking jaxlib they run beside other programs,
    not alone: ``numpyro_shapes._xla``). A stamp shape of its own, so this call compiles its own
    programs."""
    a = jnp.eye(2) + 0.1
    for f in (eigh, lambda x: spd_solve(x, jnp.ones(x.shape[-1])), spd_inv):
        assert not _xla._calls_lapack(jax.make_jaxpr(jax.vmap(f))(jnp.stack([a, a])).jaxpr)
        assert _xla._calls_lapack(jax.make_jaxpr(jax.vmap(f))(jnp.stack([jnp.eye(3)] * 2)).jaxpr)  # the check can fail
    st = ns.sims.noisy_stamps(jax.random.PRNGKey(3), jnp.tile(jnp.array([0.3, 0.0]), (3, 1)), snr=20.0,
                              setup=ns.sims.PAPER._replace(shape=(9, 11)))
    before = set(_xla._STORED)
    fit, corrected = ns.fit_and_correct(ns.galaxy_model, st.image, noise_sigma=st.noise_sigma, peak=1.0, prior=ns.EllipticityPrior(0.3))
    assert fit.status_names() == ["CONVERGED"] * 3 and np.all(np.isfinite(np.asarray(corrected.estimate)))
    new = [p for k, p in _xla._STORED.items() if k not in before and p is not None]
    assert new
    assert not any(p.lapack for p in new)
