"""Stage ``shear1d`` of ``numpyro-shapes reproduce``: design, summaries, claims, a micro run."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from numpyro_shapes import shear, sims
from numpyro_shapes.distributions import EllipticityPrior1D
from numpyro_shapes.reproduce import _common, shear1d

R = float(shear.responsivity_1d(shear1d.SIGMA_E))


@pytest.fixture(scope="module")
def micro():
    """One S/N (40), 16 base galaxies (64 stamps): every code path of ``compute``."""
    cfg = dataclasses.replace(_common.MODES["tiny"], snr_shear_1d=(40.0,), shear_1d_per_snr2=0.01, batch_size=32)
    return cfg, shear1d.compute(cfg)


def test_population_base_is_the_stratified_sample():
    """x_j = F^{-1}(1/2 + (j + 1/2)/2n): the positive half of ``quantile_population_1d(σ_e, 2n)``."""
    n = 5000
    x = shear1d.population_base(n)
    q = 0.5 + (np.arange(n) + 0.5) / (2 * n)
    cdf = np.asarray(EllipticityPrior1D(shear1d.SIGMA_E).cdf(jnp.asarray(x)))
    np.testing.assert_allclose(cdf, q, rtol=0, atol=2e-15)
    assert np.all(np.diff(x) > 0) and 0 < x[0] and x[-1] < 1


def test_reference_flux():
    assert shear1d.REFERENCE_FLUX == pytest.approx(float(sims.PAPER.flux(jnp.asarray(sims.PAPER.e_ref))), rel=1e-14)


def test_lens1_is_shear_lens():
    x = jnp.linspace(-0.95, 0.95, 11)
    full = shear.lens(jnp.stack([x, jnp.zeros_like(x)], -1), jnp.array([shear1d.G, 0.0]))
    np.testing.assert_allclose(shear1d._lens1(x, shear1d.G), full[:, 0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(full[:, 1], 0.0, atol=1e-15)


def test_rotated_partner_is_the_minus_g_stamp(micro):
    """Stamps 3, 4 of a unit, (-e, ±R n) lensed by +g, are the 90° rotations of (e, ±n) lensed
    by -g; the antithetic twins share the clean image; flux follows the lensed e."""
    _, d = micro
    simulate = shear1d._simulator(int(d["quad_order"]))  # compiled by the micro run
    eb = jnp.linspace(0.05, 0.9, int(d["chunk_bases"]))
    key, sigma, start = jax.random.PRNGKey(3), 0.07, 5
    e_p, img_p, flux = simulate(eb, start, key, sigma, shear1d.G)
    e_m, img_m, _ = simulate(eb, start, key, sigma, -shear1d.G)
    rot = lambda a: jnp.rot90(a, axes=(-2, -1))  # noqa: E731
    np.testing.assert_allclose(img_p[2::4], rot(img_m[0::4]), rtol=0, atol=1e-13)
    np.testing.assert_allclose(img_p[3::4], rot(img_m[1::4]), rtol=0, atol=1e-13)
    np.testing.assert_allclose(e_p[2::4], -e_m[0::4], atol=1e-15)
    np.testing.assert_allclose(e_m[0::4], shear1d._lens1(eb, -shear1d.G), atol=1e-15)
    noise = shear1d._noise(key, start, eb.shape[0], sims.PAPER.shape)
    np.testing.assert_allclose(img_p[0::4] - img_p[1::4], 2 * sigma * noise, atol=1e-13)
    np.testing.assert_allclose(flux, sims.PAPER.flux(jnp.stack([e_p, 0 * e_p], -1)), rtol=1e-14)
    # per-galaxy keys: the draws do not depend on the chunking
    np.testing.assert_array_equal(noise[2:5], shear1d._noise(key, start + 2, 3, sims.PAPER.shape))


def test_estimator_summary_exact_shifts_and_pairs():
    """A catalogue shifted by R g m0 has m = m0 exactly; differences and midpoints follow."""
    rng = np.random.default_rng(0)
    n = 64
    e_true = rng.uniform(-0.5, 0.5, n)
    m_a, m_b = 3e-3, -7e-3
    cats = {"a": e_true + R * shear1d.G * m_a, "b": e_true + R * shear1d.G * m_b}
    valid = np.ones(n, bool)
    valid[8:12] = False  # a dropped unit
    cats["a"][9] = np.nan  # excluded rows may hold NaN
    s = shear1d.estimator_summary(e_true, cats, valid, R, (("a", "b"),))
    assert s["m_a"] == pytest.approx(m_a, abs=1e-12) and s["m_b"] == pytest.approx(m_b, abs=1e-12)
    assert s["d_a_b"] == pytest.approx(m_a - m_b, abs=1e-12) and s["derr_a_b"] < 1e-12
    assert s["mid_a_b"] == pytest.approx(0.5 * (m_a + m_b), abs=1e-12)
    assert s["n_used"] == n - 4


def test_reduction_statistic_is_positive_iff_abs_m_falls():
    rng = np.random.default_rng(1)
    for _ in range(200):
        ma, mb = rng.normal(size=2)
        data = {"x_d_a_b": np.array([ma - mb]), "x_derr_a_b": np.array([0.0]),
                "x_mid_a_b": np.array([0.5 * (ma + mb)]), "x_miderr_a_b": np.array([1e-9])}
        u, _, v = shear1d._reduction(data, "x", "a", "b", 0)
        assert (u > 0) == (abs(ma) < abs(mb))
        assert v == ("agrees" if u > 2e-9 else "disagrees" if u < -2e-9 else "inconclusive")


def test_combine_all_of():
    ag, inc, dis = (1.0, 0.1, "agrees", "a"), (0.1, 0.1, "inconclusive", "i"), (-1.0, 0.1, "disagrees", "d")
    assert shear1d._combine([ag, ag])[2] == "agrees"
    assert shear1d._combine([ag, inc])[2:] == ("inconclusive", "i")
    assert shear1d._combine([ag, inc, dis])[2:] == ("disagrees", "d")


def test_micro_run_identities_and_effects(micro):
    cfg, d = micro
    n = cfg.n_at(cfg.shear_1d_per_snr2, 40.0)
    assert d["n_stamps"][0] == 4 * n and d["snr"].tolist() == [40.0]
    for est in ("mle", "map"):
        # the global correction moves m by exactly minus the prediction on the same galaxies
        assert d[f"{est}_d_gl_raw"][0] == pytest.approx(-d[f"{est}_pred_first"][0], rel=1e-9, abs=1e-12)
        assert d[f"{est}_derr_gl_raw"][0] < 1e-12
        assert d[f"{est}_err_gl"][0] == pytest.approx(d[f"{est}_err_raw"][0], rel=1e-9)
        assert 0 <= d[f"{est}_units_dropped"][0] <= d[f"{est}_n_failed"][0] <= 4 * n
        for k in ("m_raw", "m_pg", "m_gl", "err_raw", "err_pg", "pred_first", "gal_per_s"):
            key = k if k == "gal_per_s" else f"{est}_{k}"
            assert np.all(np.isfinite(d[key])), key
    # the MAP's prior-induced bias is large and negative, the per-galaxy correction removes most of it
    assert d["map_m_raw"][0] < -10 * d["map_err_raw"][0]
    assert d["map_pred_first"][0] < -10 * d["map_err_raw"][0]
    assert abs(d["map_d_pg_raw"][0]) > 10 * d["map_derr_pg_raw"][0]
    assert abs(d["map_m_pg"][0]) < 0.2 * abs(d["map_m_raw"][0])
    # population curve: first-order m scales exactly as nu^-2
    nu = d["nu_curve"]
    for k in ("map_curve_first", "mle_curve_first", "map_curve_first_fixed_flux"):
        np.testing.assert_allclose(d[k] * nu**2, d[k][0] * nu[0] ** 2, rtol=1e-9)
    assert d["curve_tail_mass"] < 1e-5


def test_micro_figures_and_claims(micro, tmp_path):
    _, d = micro
    paths = shear1d.figures(d, tmp_path)
    assert [p.name for p in paths] == ["fig_sim1DMLE.png", "fig_sim1DMAP.png"]
    assert all(p.stat().st_size > 10_000 for p in paths)
    cl = shear1d.claims(d)
    keys = [c.key for c in cl]
    assert len(keys) == len(set(keys)) >= 6 and all(k.startswith("shear1d_") for k in keys)
    for c in cl:
        assert isinstance(c, _common.Claim) and math.isfinite(c.value) and c.error >= 0
        assert c.verdict in _common.VERDICTS and c.note
    by = {c.key: c for c in cl}
    assert by["shear1d_map_raw_above_requirement"].verdict == "agrees"  # |m| ~ 0.05 >> 2e-3, at 10σ+


def test_claim_rules_on_constructed_numbers():
    """Verdicts follow the stated rules on numbers built to pass / fail them."""
    snr = np.array([10.0, 20.0, 30.0, 40.0])
    z = np.zeros(4)
    d = {"snr": snr}
    for est in ("mle", "map"):
        for k in ("raw", "pg", "gl"):
            d[f"{est}_m_{k}"], d[f"{est}_err_{k}"] = z + 0.0, z + 1e-4
        for a, b in shear1d._PAIRS:
            d[f"{est}_d_{a}_{b}"], d[f"{est}_derr_{a}_{b}"] = z.copy(), z + 1e-5
            d[f"{est}_mid_{a}_{b}"], d[f"{est}_miderr_{a}_{b}"] = z.copy(), z + 1e-4

    def set_(est, kind, m):
        d[f"{est}_m_{kind}"] = np.asarray(m, float)
        for a, b in shear1d._PAIRS:
            d[f"{est}_d_{a}_{b}"] = d[f"{est}_m_{a}"] - d[f"{est}_m_{b}"]
            d[f"{est}_mid_{a}_{b}"] = 0.5 * (d[f"{est}_m_{a}"] + d[f"{est}_m_{b}"])

    # MLE: corrections halve a clearly biased m everywhere; per-galaxy at nu=10 far off
    set_("mle", "raw", [-0.05, -0.01, -0.005, -0.003])
    set_("mle", "pg", [-0.02, -0.005, -0.002, -0.001])
    set_("mle", "gl", [-0.02, -0.005, -0.002, -0.001])
    # MAP: raw far off; per-galaxy tiny; global poor at low S/N
    set_("map", "raw", [-0.4, -0.15, -0.08, -0.05])
    set_("map", "pg", [0.004, -0.001, -0.0005, -0.0002])
    set_("map", "gl", [0.4, 0.06, 0.02, 0.009])
    by = {c.key: c.verdict for c in shear1d.claims(d)}
    assert by == {k: "agrees" for k in by}, by
    # now the global correction makes the MLE worse at nu = 30
    set_("mle", "gl", [-0.02, -0.005, -0.009, -0.001])
    by = {c.key: c.verdict for c in shear1d.claims(d)}
    assert by["shear1d_mle_global_reduces"] == "disagrees" and by["shear1d_mle_corrections_reduce"] == "disagrees"
    # and the corrected MAP at 40 is far outside the requirement
    set_("map", "pg", [0.004, -0.001, -0.0005, -0.004])
    assert {c.key: c.verdict for c in shear1d.claims(d)}["shear1d_map_meets_requirement_nu40"] == "disagrees"
