"""Hierarchical shear inference: exact toy checks, two-stage vs joint, coverage, paired m, bad input.

Toy problem (answers exact): each galaxy's "observation" is e_hat = e + N(0, s^2 I) with
e = lens(e_s, g), e_s ~ EllipticityPrior(sigma_e); its posterior under an interim prior pi is
p(e | e_hat) ∝ N(e_hat; e, s^2) pi(e) on the disk, drawn exactly by rejection, and the
marginal likelihood p(e_hat | g) = ∫ N(e_hat; lens(e_s, g), s^2) p_s(e_s) de_s is a quadrature
over the disk (polar Gauss-Legendre, converged to 1e-13). Statistical assertions are in units
of their own Monte Carlo or binomial errors, with fixed seeds.
"""

from __future__ import annotations

import importlib.util
import logging
import math
import pathlib
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
import pytest
from jax.scipy.special import logsumexp

from numpyro_shapes import hierarchical as H
from numpyro_shapes import posterior, shear, sims
from numpyro_shapes.distributions import EllipticityPrior, UniformDisk
from numpyro_shapes.errors import ShapesShapeError, ShapesValueError
from numpyro_shapes.fit import fit_map
from numpyro_shapes.models import galaxy_model

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"
SIGMA_E = 0.3
#: Stage-1 chunk (fit and sampler) and draws per galaxy shared by every pixel-level test (and
#: the example's test), so that they share compilations.
CHUNK = 32
DRAWS = 64


# --------------------------------------------------------------------------------------
# toy helpers
# --------------------------------------------------------------------------------------


def toy_observations(key, n, g, s, sigma_e=SIGMA_E, e_s=None, noise=None):
    k1, k2 = jax.random.split(key) if key is not None else (None, None)
    e_s = EllipticityPrior(sigma_e).sample(k1, (n,)) if e_s is None else e_s
    noise = s * jax.random.normal(k2, (n, 2)) if noise is None else noise
    return np.asarray(shear.lens(e_s, jnp.asarray(g)) + noise)


def toy_draws(key, e_hat, s, K, interim_sigma=None, oversample=16):
    """Exact draws of p(e | e_hat) ∝ N(e_hat; e, s^2) pi(e) on the disk by rejection;
    pi = UniformDisk (``interim_sigma=None``) or EllipticityPrior(interim_sigma) (unnormalised,
    maximum 1 at e = 0).

    Proposals N(c, s^2) with c on the ray of e_hat at the posterior mode (flat prior: e_hat
    itself), pulled inside |c| <= 0.9 (so that an e_hat far outside the disk still proposes near
    its posterior). The log acceptance ratio is
    f(e) = a·e + b + log pi(e), a = (e_hat - c)/s^2, b = (|c|^2 - |e_hat|^2)/2s^2, whose maximum
    over the disk lies along a: |a| + b for the flat prior, and at the root r of
    |a| = 2r/(1 - r^2) + r/sigma^2 (bisection) for the other; subtracting it bounds the
    acceptance probability by 1, so every draw is exact.
    """
    n = e_hat.shape[0]
    mod = np.sqrt(np.sum(e_hat**2, -1, keepdims=True))
    if interim_sigma is None:
        r_c = np.minimum(mod[:, 0], 0.9)
    else:  # the posterior mode along e_hat: (|e_hat| - r)/s^2 = 2r/(1 - r^2) + r/sigma^2
        lo, hi = np.zeros(n), np.ones(n)
        for _ in range(60):
            r = 0.5 * (lo + hi)
            pos = (mod[:, 0] - r) / s**2 - 2 * r / (1 - r**2) - r / interim_sigma**2 > 0
            lo, hi = np.where(pos, r, lo), np.where(pos, hi, r)
        r_c = np.minimum(0.5 * (lo + hi), 0.9)
    c = e_hat * (r_c[:, None] / np.maximum(mod, 1e-300))
    a = (e_hat - c) / s**2
    b = (np.sum(c**2, -1) - np.sum(e_hat**2, -1)) / (2 * s**2)
    amod = np.sqrt(np.sum(a**2, -1))
    if interim_sigma is None:
        log_bound = amod + b
    else:
        lo, hi = np.zeros(n), np.ones(n)
        for _ in range(60):
            r = 0.5 * (lo + hi)
            pos = amod - 2 * r / (1 - r**2) - r / interim_sigma**2 > 0
            lo, hi = np.where(pos, r, lo), np.where(pos, hi, r)
        r = 0.5 * (lo + hi)
        log_bound = amod * r + b + np.log1p(-(r**2)) - r**2 / (2 * interim_sigma**2)
    out = np.zeros((n, K, 2))
    todo = np.arange(n)
    while todo.size:
        key, k1, k2 = jax.random.split(key, 3)
        prop = c[todo, None, :] + s * np.asarray(jax.random.normal(k1, (todo.size, oversample * K, 2)))
        u2 = np.sum(prop**2, -1)
        inside = u2 < 1
        log_acc = np.sum(a[todo, None, :] * prop, -1) + (b - log_bound)[todo, None]
        if interim_sigma is not None:
            log_acc = log_acc + np.log1p(-np.minimum(u2, 1 - 1e-16)) - u2 / (2 * interim_sigma**2)
        acc = inside & (np.log(np.asarray(jax.random.uniform(k2, u2.shape))) < log_acc)
        first = np.argsort(~acc, axis=1, kind="stable")[:, :K]  # the first K accepted proposals
        full = acc.sum(1) >= K
        out[todo[full]] = np.take_along_axis(prop, first[..., None], axis=1)[full]
        todo = todo[~full]
    return out


def disk_quadrature(n_u=64, n_theta=128):
    """Nodes and weights of ∫_disk f de: Gauss-Legendre in u = |e|^2, uniform in angle."""
    x, w = np.polynomial.legendre.leggauss(n_u)
    u, wu = 0.5 * (x + 1), 0.5 * w
    th = 2 * np.pi * (np.arange(n_theta) + 0.5) / n_theta
    r = np.sqrt(u)
    nodes = np.stack([r[:, None] * np.cos(th), r[:, None] * np.sin(th)], -1).reshape(-1, 2)
    weights = (0.5 * wu[:, None] * np.full(n_theta, 2 * np.pi / n_theta)).reshape(-1)
    return jnp.asarray(nodes), jnp.asarray(weights)


@jax.jit
def _exact_ll(e_hat, s, g, sigma_e, nodes, weights):
    e = shear.lens(nodes, g)
    lp = EllipticityPrior(sigma_e).log_prob(nodes)
    d2 = jnp.sum((e_hat[:, None, :] - e[None]) ** 2, -1)
    return logsumexp(jnp.log(weights) + lp - d2 / (2 * s**2), axis=-1)


@jax.jit
def _exact_ll_no_jacobian(e_hat, s, g, sigma_e, nodes, weights):
    """The wrong density p_s(unlens(e, g)) without |de_s/de| (unnormalised), over e-space nodes."""
    lp = EllipticityPrior(sigma_e).log_prob(shear.lens(nodes, -g))
    d2 = jnp.sum((e_hat[:, None, :] - nodes[None]) ** 2, -1)
    return logsumexp(jnp.log(weights) + lp - d2 / (2 * s**2), axis=-1)


def grid_posterior(fn, e_hat, s, centre, scale, n=15, half_width=4.5):
    """Posterior mean and covariance of g on a (n x n) grid (flat prior), by the trapezoid rule."""
    nodes, weights = disk_quadrature()
    t = np.linspace(-half_width, half_width, n)
    G = np.stack(np.meshgrid(centre[0] + t * scale[0], centre[1] + t * scale[1], indexing="ij"), -1).reshape(-1, 2)
    ll = np.array([float(jnp.sum(fn(jnp.asarray(e_hat), s, jnp.asarray(gg), SIGMA_E, nodes, weights))) for gg in G])
    p = np.exp(ll - ll.max())
    p /= p.sum()
    mean = p @ G
    d = G - mean
    return mean, np.einsum("k,ki,kj->ij", p, d, d)


@pytest.fixture(scope="module")
def toy():
    """100 galaxies, s = 0.2, g = (0.05, -0.03), 200 exact draws each under the flat interim prior."""
    key = jax.random.PRNGKey(20161214)
    k1, k2 = jax.random.split(key)
    g = np.array([0.05, -0.03])
    s = 0.2
    e_hat = toy_observations(k1, 100, g, s)
    draws = toy_draws(k2, e_hat, s, 200)
    interim = H.interim_samples(draws, UniformDisk())
    lap = H.shear_laplace(interim, None, sigma_e=SIGMA_E)
    mean, cov = grid_posterior(_exact_ll, e_hat, s, lap.mode, lap.stderr)
    return dict(g=g, s=s, e_hat=e_hat, draws=draws, interim=interim, lap=lap, grid_mean=mean, grid_cov=cov)


# --------------------------------------------------------------------------------------
# the density and the estimator
# --------------------------------------------------------------------------------------


def test_fast_density_equals_shear_module(key):
    k1, k2 = jax.random.split(key)
    e = EllipticityPrior(0.5).sample(k1, (500,))
    fast_fn = jax.jit(H._lensed_log_prob_prior)
    ref_fn = jax.jit(lambda e, g, sig: shear.lensed_log_prob(EllipticityPrior(sig), e, g))
    for g, sig in (([0.02, -0.01], 0.3), ([0.3, -0.5], 0.2), ([-0.7, 0.1], 0.9)):
        g, sig = jnp.asarray(g), jnp.asarray(sig)
        np.testing.assert_allclose(fast_fn(e, g, sig), ref_fn(e, g, sig), rtol=1e-11, atol=1e-11)
    # and the fused per-galaxy likelihood is the log-mean-exp of the reweighting ratios
    lw = jnp.log(jax.random.dirichlet(k2, jnp.ones(50), (10,)))
    li = UniformDisk().log_prob(e[:500].reshape(10, 50, 2))
    ee = e.reshape(10, 50, 2)
    g = jnp.array([0.05, 0.02])
    got = jax.vmap(lambda a, b, c: H.galaxy_log_likelihood(a, b, c, g, 0.3, correct=False))(ee, lw, li)
    want = logsumexp(lw + shear.lensed_log_prob(EllipticityPrior(0.3), ee, g) - li, axis=-1)
    np.testing.assert_allclose(got, want, rtol=1e-12)
    via_interim = H.log_likelihood(H.interim_samples(ee, UniformDisk(), log_weights=lw), g, 0.3, correct=False)
    np.testing.assert_allclose(via_interim, want, rtol=1e-12)
    # the correction is sum_k (u_k - w_k)^2 / 2, between 0 and 1/2
    corr = jax.vmap(lambda a, b, c: H.galaxy_log_likelihood(a, b, c, g, 0.3))(ee, lw, li) - got
    assert np.all((np.asarray(corr) >= 0) & (np.asarray(corr) < 0.5))
    # a custom population (EllipticityPrior itself, through shear.lensed_log_prob) gives the same
    custom = H.log_likelihood(H.interim_samples(ee, UniformDisk(), log_weights=lw), g, 0.3, population=EllipticityPrior)
    np.testing.assert_allclose(custom, got + corr, rtol=1e-11)


@pytest.mark.xdist_group("hierarchical_toy")  # one worker builds the toy fixture
def test_reweighted_likelihood_matches_quadrature(toy):
    """Σ_i ℓ_i(g) - ℓ_i(g0) against the exact quadrature, in units of its delta-method Monte
    Carlo error; the same comparison against a model without the lensing Jacobian fails."""
    interim, e_hat, s = toy["interim"], jnp.asarray(toy["e_hat"]), toy["s"]
    nodes, weights = disk_quadrature()
    g0 = jnp.asarray(toy["g"])
    lr0 = jax.vmap(lambda e, li: H._log_ratio(e, li, g0, SIGMA_E, None))(interim.e, interim.log_interim)
    exact0 = _exact_ll(e_hat, s, g0, SIGMA_E, nodes, weights)
    wrong0 = _exact_ll_no_jacobian(e_hat, s, g0, SIGMA_E, nodes, weights)
    pulls, wrong_pulls = [], []
    for dg in ([0.1, 0.0], [0.0, -0.1], [-0.08, 0.08]):
        g1 = g0 + jnp.asarray(dg)
        lr1 = jax.vmap(lambda e, li: H._log_ratio(e, li, g1, SIGMA_E, None))(interim.e, interim.log_interim)
        est = H.log_likelihood(interim, g1, SIGMA_E) - H.log_likelihood(interim, g0, SIGMA_E)
        # delta method: Var[log mean r1 - log mean r0] = Σ_k w_k^2 (r1/L1 - r0/L0)^2 per galaxy
        w = jnp.exp(interim.log_weights)
        u1 = jnp.exp(lr1 - logsumexp(interim.log_weights + lr1, axis=-1, keepdims=True))
        u0 = jnp.exp(lr0 - logsumexp(interim.log_weights + lr0, axis=-1, keepdims=True))
        err = float(jnp.sqrt(jnp.sum(w**2 * (u1 - u0) ** 2)))
        exact = float(jnp.sum(_exact_ll(e_hat, s, g1, SIGMA_E, nodes, weights) - exact0))
        wrong = float(jnp.sum(_exact_ll_no_jacobian(e_hat, s, g1, SIGMA_E, nodes, weights) - wrong0))
        pulls.append((float(jnp.sum(est)) - exact) / err)
        wrong_pulls.append((float(jnp.sum(est)) - wrong) / err)
        assert abs(exact) > 10 * err, (exact, err)  # the likelihood really changes over this step
    assert np.max(np.abs(pulls)) < 4, pulls
    assert np.max(np.abs(wrong_pulls)) > 10, wrong_pulls


@pytest.mark.xdist_group("hierarchical_toy")  # one worker builds the toy fixture
def test_repeated_shear_posterior_compiles_nothing_and_the_progress_bar_path_agrees(toy, caplog):
    """A second call with the same settings and data shapes compiles nothing: NumPyro's
    ``MCMC.run`` compiled its sampling loop at every call and kept every compiled loop, so a few
    hundred calls in one process (the coverage test) exhausted the memory-map limit and the
    next compilation segfaulted. The progress-bar path (NumPyro's MCMC) samples the same posterior:
    the same mean within four combined Monte Carlo errors, the same posterior standard deviation
    within 30% (with 2 x 150 draws of a 2-D posterior the estimate's own relative error is about
    5%)."""
    interim = toy["interim"]
    kw = dict(sigma_e=SIGMA_E, num_warmup=100, num_samples=150)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", H.ReweightingWarning)
        H.shear_posterior(interim, None, key=jax.random.PRNGKey(2), **kw)
        with jax.log_compiles(), caplog.at_level(logging.WARNING, logger="jax"):
            again = H.shear_posterior(interim, None, key=jax.random.PRNGKey(3), **kw)
        compiled = [r.getMessage()[:120] for r in caplog.records if "Compiling" in r.getMessage()]
        assert not compiled, compiled[:3]
        bar = H.shear_posterior(interim, None, key=jax.random.PRNGKey(4), progress_bar=True, **kw)
    assert again.idata.posterior["g"].shape == bar.idata.posterior["g"].shape == (2, 150, 2)
    err = np.sqrt(again.mcmc_stderr**2 + bar.mcmc_stderr**2)
    assert np.all(np.abs(again.mean - bar.mean) < 4 * err), (again.mean, bar.mean, err)
    assert np.all(np.abs(again.stderr / bar.stderr - 1) < 0.3)


@pytest.mark.xdist_group("hierarchical_toy")  # one worker builds the toy fixture
def test_nuts_and_laplace_match_the_exact_posterior(toy):
    interim, lap = toy["interim"], toy["lap"]
    mean, cov = toy["grid_mean"], toy["grid_cov"]
    sd = np.sqrt(np.diag(cov))
    with warnings.catch_warnings():
        warnings.simplefilter("error", H.ReweightingWarning)  # 200 draws are plenty: no warning
        post = H.shear_posterior(interim, None, sigma_e=SIGMA_E, key=jax.random.PRNGKey(1))
    err = np.sqrt(post.mcmc_stderr**2 + post.interim_stderr**2)
    assert np.all(np.abs(post.mean - mean) < 4 * err), (post.mean, mean, err)
    ess = (post.stderr / post.mcmc_stderr) ** 2
    assert np.all(np.abs(post.stderr / sd - 1) < 4 / np.sqrt(2 * ess) + 2 * post.interim_stderr / sd)
    assert np.all(post.r_hat < 1.02)
    # the Laplace approximation: mode - mean is O(sd / sqrt(n)); covariance to a few per cent
    assert np.all(np.abs(lap.mode - mean) < 4 * lap.interim_stderr + 0.1 * sd)
    np.testing.assert_allclose(lap.cov, cov, rtol=0.05, atol=0.05 * sd.max() ** 2)
    assert lap.converged and np.all(lap.interim_stderr < 0.1 * sd)
    # the truth is covered (a 100-galaxy posterior: within 4 sd)
    assert np.all(np.abs(post.mean - toy["g"]) < 4 * post.stderr)
    # ArviZ summaries
    idata = post.idata
    assert idata.posterior["g"].shape == (2, 500, 2)
    assert list(idata.posterior["g"].coords["component"].values) == ["g1", "g2"]
    assert idata.reweighting["ess"].shape == (100,)
    assert np.all(idata.reweighting["ess"].values <= 200 + 1e-9)
    assert "diverging" in idata.sample_stats
    lo, hi = post.interval(0.95).T
    assert np.all(lo < post.mean) and np.all(post.mean < hi)


def _grid_moments(interim, centre, scale, n, half_width=7.0):
    """Mean and covariance of the reweighted posterior (flat prior on g) on a fine n x n grid."""
    t = np.linspace(-half_width, half_width, n)
    G = np.stack(np.meshgrid(centre[0] + t * scale[0], centre[1] + t * scale[1], indexing="ij"), -1).reshape(-1, 2)
    inside = np.sum(G**2, 1) < 1
    one = jax.vmap(lambda gg, data: jnp.sum(H.log_likelihood(data, gg, SIGMA_E)), in_axes=(0, None))
    f = jax.jit(lambda gs, data: jax.lax.map(lambda b: one(b, data), gs.reshape(n, n, 2)).reshape(-1))
    ll = np.where(inside, np.asarray(f(jnp.asarray(np.where(inside[:, None], G, 0.0)), interim)), -np.inf)
    p = np.exp(ll - ll.max())
    p /= p.sum()
    mean = p @ G
    d = G - mean
    return mean, np.einsum("k,ki,kj->ij", p, d, d)


@pytest.mark.xdist_group("hierarchical_toy")  # one worker builds the toy fixture
def test_quadrature_moments_are_those_of_the_posterior(toy):
    """shear_moments: the Gauss-Hermite mean and covariance equal a fine grid of the same
    reweighted posterior (to 1e-6 sd, within its own error estimate), on 8 galaxies, where the
    posterior is skewed enough that its mode is not its mean, and on all 100; and the mean
    equals the exact (quadrature) posterior mean within the interim Monte Carlo error."""
    interim = toy["interim"]
    sub = H.InterimSamples(*(x[:8] for x in interim))
    results = []
    for data, n in ((sub, 161), (interim, 101)):
        mo = H.shear_moments(data, None, sigma_e=SIGMA_E)
        results.append(mo)
        mean, cov = _grid_moments(data, mo.laplace.mode, mo.laplace.stderr, n)
        sd = np.sqrt(np.diag(cov))
        assert np.all(np.abs(mo.mean - mean) < 1e-6 * sd), ((mo.mean - mean) / sd)
        assert np.all(np.abs(mo.mean - mean) <= 10 * mo.quadrature_error + 1e-9 * sd)
        np.testing.assert_allclose(mo.cov, cov, rtol=1e-5, atol=1e-5 * sd.max() ** 2)
        assert mo.names == ("g1", "g2") and mo.order == 10
    # the small posterior's mean differs from its mode by much more than the quadrature error
    small = results[0]
    assert np.max(np.abs(small.mean - small.laplace.mode) / small.stderr) > 1e-3
    assert np.all(small.quadrature_error < 1e-5 * small.stderr)
    # against the exact posterior (no interim draws): within the interim Monte Carlo error
    assert np.all(np.abs(mo.mean - toy["grid_mean"]) < 4 * mo.interim_stderr), (mo.mean, toy["grid_mean"], mo.interim_stderr)
    assert np.all(mo.interim_stderr < 0.1 * mo.stderr)


def test_sigma_e_is_inferred(key):
    """sigma_e latent: the NUTS posterior covers the truth and agrees with the Newton mode."""
    k1, k2 = jax.random.split(key)
    g, s = np.array([0.02, -0.01]), 0.1
    e_hat = toy_observations(k1, 300, g, s)
    interim = H.interim_samples(toy_draws(k2, e_hat, s, 32), UniformDisk())
    post = H.shear_posterior(interim, None, sigma_e=dist.Uniform(0.05, 0.8), key=jax.random.PRNGKey(3), num_warmup=200, num_samples=300)
    lap = H.shear_laplace(interim, None, sigma_e=0.25, fit_sigma_e=True)
    assert post.names == ("g1", "g2", "sigma_e") and lap.names == post.names
    assert abs(post.mean[2] - SIGMA_E) < 4 * post.stderr[2]
    assert post.stderr[2] < 0.05  # sigma_e is really measured
    err = np.sqrt(post.mcmc_stderr**2 + post.interim_stderr**2 + lap.interim_stderr**2)
    assert np.all(np.abs(post.mean - lap.mode) < 4 * err + 0.1 * post.stderr)
    assert np.all(np.abs(post.mean[:2] - g) < 4 * post.stderr[:2])
    # the quadrature mean of the same posterior (3-D): NUTS agrees within its chains' error
    mo = H.shear_moments(interim, None, sigma_e=0.25, fit_sigma_e=True, order=8)
    assert mo.names == post.names
    assert np.all(np.abs(post.mean - mo.mean) < 4 * post.mcmc_stderr), (post.mean, mo.mean, post.mcmc_stderr)
    assert np.all(mo.quadrature_error < 0.01 * mo.stderr)


def test_finite_sample_correction_removes_the_shrinkage(key):
    """With the interim prior equal to the population, log of a K-draw mean is biased by a
    penalty ∝ |g|^2 / K that shrinks g (m < 0); the delta-method correction removes it.
    Paired ±g on the same shapes and noise, K = 8."""
    k1, k2, k3 = jax.random.split(key, 3)
    n, s, K = 6000, 0.1, 8
    g = np.array([0.02, -0.01])
    e_s = EllipticityPrior(SIGMA_E).sample(k1, (n,))
    noise = s * jax.random.normal(k2, (n, 2))
    res = {}
    for sign in (1, -1):
        e_hat = toy_observations(None, n, sign * g, s, e_s=e_s, noise=noise)
        interim = H.interim_samples(toy_draws(k3, e_hat, s, K, interim_sigma=SIGMA_E), EllipticityPrior(SIGMA_E))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", H.ReweightingWarning)
            res[sign] = {c: H.shear_laplace(interim, None, sigma_e=SIGMA_E, correct=c) for c in (True, False)}
    for corr in (True, False):
        p, m_ = res[1][corr], res[-1][corr]
        m = (p.mode - m_.mode) / (2 * g) - 1
        m_err = np.sqrt(np.sum((p.influence - m_.influence) ** 2, axis=0)) / (2 * np.abs(g))
        m_proj, m_proj_err = (m @ g**2) / (g @ g), np.sqrt(m_err**2 @ g**4) / (g @ g)
        if corr:
            assert abs(m_proj) < 4 * m_proj_err, (m, m_err)
        else:
            assert m_proj < -4 * m_proj_err, (m, m_err)


@pytest.mark.slow  # a long statistical run: in `-m slow`, out of the default run
def test_laplace_coverage_on_toy_populations(key):
    """200 independent toy populations: the Laplace 68% / 95% intervals contain the truth at
    the nominal rate (binomial errors over 400 intervals)."""
    g, s, n, K, P = np.array([0.02, -0.01]), 0.15, 60, 64, 200
    hits = {0.68: [], 0.95: []}
    z = {0.68: 0.994457883, 0.95: 1.959963985}
    for p in range(P):
        k1, k2 = jax.random.split(jax.random.fold_in(key, p))
        e_hat = toy_observations(k1, n, g, s)
        interim = H.interim_samples(toy_draws(k2, e_hat, s, K), UniformDisk())
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", H.ReweightingWarning)  # the odd galaxy with ESS < 10 of 64
            lap = H.shear_laplace(interim, None, sigma_e=SIGMA_E)
        for q in hits:
            hits[q].append(np.abs(lap.mode - g) <= z[q] * lap.stderr)
    for q, h in hits.items():
        rate, err = float(np.mean(h)), math.sqrt(q * (1 - q) / (2 * P))
        assert abs(rate - q) < 4 * err, (q, rate, err)


@pytest.mark.xdist_group("hierarchical_toy")
def test_datatree_output_for_arviz_1(monkeypatch, toy):
    """Where ArviZ is 1.x (no InferenceData) the posterior is an xarray.DataTree with the same
    groups; the NUTS run is the cached one of the test above (same shapes and settings)."""
    import arviz as az
    import xarray as xr

    monkeypatch.setattr(az, "__version__", "1.0.0")
    post = H.shear_posterior(toy["interim"], None, sigma_e=SIGMA_E, key=jax.random.PRNGKey(1))
    assert isinstance(post.idata, xr.DataTree)
    assert {"posterior", "sample_stats", "reweighting"} <= set(post.idata.children)
    assert post.idata.posterior["g"].shape == (2, 500, 2)
    assert post.idata["reweighting"]["ess"].shape == (100,)
    assert post.idata.posterior.attrs["method"] == "two-stage"
    assert post.interval(0.68).shape == (2, 2)


@pytest.mark.xdist_group("hierarchical_toy")  # one worker builds the toy fixture
def test_too_few_draws_warn(toy):
    """Asking for more effective draws than there are (min_ess > K) must warn, as must a Monte
    Carlo error above the allowed fraction of the posterior width."""
    with pytest.warns(H.ReweightingWarning, match="ESS below min_ess"):
        lap = H.shear_laplace(toy["interim"], None, sigma_e=SIGMA_E, min_ess=250)
    assert np.all(lap.ess <= 200 + 1e-9)
    with pytest.warns(H.ReweightingWarning, match="posterior standard deviations"):
        H.shear_laplace(toy["interim"], None, sigma_e=SIGMA_E, max_interim_error=0.01)
    with warnings.catch_warnings():
        warnings.simplefilter("error", H.ReweightingWarning)
        H.shear_laplace(toy["interim"], None, sigma_e=SIGMA_E)  # the defaults: no warning here


# --------------------------------------------------------------------------------------
# pixel level
# --------------------------------------------------------------------------------------


def _stamps(key, e_s, g, snr, noise=None):
    e_true = shear.lens(e_s, jnp.asarray(g))
    clean = sims.noiseless_stamps(e_true)  # peak I0 = 1: the flux follows e
    sigma = float(sims.noise_sigma_for_snr(snr))
    noise = jax.random.normal(key, clean.image.shape) if noise is None else noise
    return clean.image + sigma * noise, sigma


def _stage1(images, sigma, key, draws=DRAWS):
    """Per-galaxy MAP (prior = interim) and laplace-is draws on the generative model (peak = 1)."""
    prior = EllipticityPrior(SIGMA_E)
    fit = fit_map(galaxy_model, images, noise_sigma=sigma, prior=prior, peak=1.0, method="fast", batch_size=CHUNK)
    idata = posterior.sample(galaxy_model, images, noise_sigma=sigma, method="laplace-is", fit=fit, num_draws=draws, key=key,
                             prior=prior, peak=1.0, batch_size=CHUNK)
    return fit, idata


@pytest.mark.slow  # a long statistical run: in `-m slow`, out of the default run
@pytest.mark.xdist_group("hierarchical")
def test_two_stage_agrees_with_joint(key):
    """8 galaxies at S/N 20: the two-stage posterior of g (64 laplace-is draws under the interim
    prior, reweighted) and the joint NUTS posterior of g, e_s and the pixels agree within their
    Monte Carlo errors."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    g = np.array([0.05, -0.03])
    e_s = EllipticityPrior(SIGMA_E).sample(k1, (8,))
    images, sigma = _stamps(k2, e_s, g, 20.0)
    fit, idata = _stage1(images, sigma, k3)
    two = H.shear_posterior(idata, EllipticityPrior(SIGMA_E), sigma_e=SIGMA_E, key=k4)
    joint = H.joint_shear_posterior(images, noise_sigma=sigma, peak=1.0, sigma_e=SIGMA_E, init_e=fit.flat, key=k4,
                                    num_warmup=150, num_samples=150)
    err = np.sqrt(two.mcmc_stderr**2 + two.interim_stderr**2 + joint.mcmc_stderr**2)
    assert np.all(np.abs(two.mean - joint.mean) < 4 * err), (two.mean, joint.mean, err)
    ess_j = (joint.stderr / joint.mcmc_stderr) ** 2
    assert np.all(np.abs(two.stderr / joint.stderr - 1) < 4 / np.sqrt(2 * ess_j) + 0.05)
    assert np.all(joint.r_hat < 1.05)
    assert joint.idata.posterior["e_s"].shape[-2:] == (8, 2)


@pytest.mark.slow  # a long statistical run: in `-m slow`, out of the default run
@pytest.mark.xdist_group("hierarchical")
def test_paired_m_at_snr_10_is_small_where_the_map_is_biased(key):
    """Paired +g / -g on the same 64 intrinsic shapes with the same (and antithetic) noise at
    S/N 10: the hierarchical posterior's m is consistent with zero while the uncorrected MAP's
    m on the same stamps is strongly negative."""
    k1, k2, k3 = jax.random.split(key, 3)
    g = np.array([0.02, -0.01])
    nb = 64
    e_s = jnp.repeat(EllipticityPrior(SIGMA_E).sample(k1, (nb,)), 2, axis=0)
    noise = jax.random.normal(k2, (nb, 10, 10))
    noise = jnp.stack([noise, -noise], axis=1).reshape(2 * nb, 10, 10)
    modes, infl, raw = {}, {}, {}
    for sign in (1, -1):
        images, sigma = _stamps(None, e_s, sign * g, 10.0, noise=noise)
        fit, idata = _stage1(images, sigma, k3)
        lap = H.shear_laplace(idata, EllipticityPrior(SIGMA_E), sigma_e=SIGMA_E)
        modes[sign], infl[sign] = lap.mode, lap.influence.reshape(nb, 2, 2).sum(1)
        raw[sign] = shear.estimate(fit.ellipticity(), shear.responsivity_prior(SIGMA_E), valid=fit.converged, group_size=2)
    m = (modes[1] - modes[-1]) / (2 * g) - 1
    m_err = np.sqrt(np.sum((infl[1] - infl[-1]) ** 2, axis=0)) / (2 * np.abs(g))
    assert np.all(np.abs(m) < 4 * m_err), (m, m_err)
    assert np.all(m_err < 0.1)
    m_raw = (np.asarray(raw[1].g) - np.asarray(raw[-1].g)) / (2 * g) - 1
    assert np.all(m_raw < m - 5 * m_err), (m_raw, m)  # the MAP of the same stamps is biased by ~ -0.3


@pytest.mark.xdist_group("hierarchical")
def test_example_runs():
    spec = importlib.util.spec_from_file_location("hierarchical_shear", EXAMPLES / "hierarchical_shear.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = mod.main(n=8, snr=20.0, draws=DRAWS)  # the shapes of test_two_stage_agrees_with_joint: shared compilations
    post, lap = out["posterior"], out["laplace"]
    assert post.mean.shape == (2,) and lap.mode.shape == (2,)
    assert np.all(np.abs(post.mean - out["g"]) < 4 * post.stderr)
    assert np.all(np.abs(post.mean - lap.mode) < 0.3 * post.stderr)  # mean - mode: O(sd / sqrt(n)) + MCMC error
    assert post.idata.reweighting["ess"].shape == (8,)
    mo = out["moments"]  # the same posterior's mean by quadrature: NUTS agrees within its chains' error
    assert np.all(np.abs(post.mean - mo.mean) < 4 * post.mcmc_stderr), (post.mean, mo.mean, post.mcmc_stderr)


@pytest.mark.slow
@pytest.mark.parametrize("snr", [10.0, 20.0])
def test_pixel_coverage_of_nuts_intervals(snr):
    """100 independent pixel-level populations of 256 galaxies (intrinsic e from the prior,
    g = (0.02, -0.01)): the 68% and 95% NUTS intervals of g1 and g2 contain the truth at the
    nominal rate (binomial errors over 200 intervals). About 12 minutes per S/N on 2 cores;
    ``benchmarks/bench_hierarchical.py coverage`` is the same run with its record."""
    g, n_pop, n_gal = np.array([0.02, -0.01]), 100, 256
    hits = {0.68: 0, 0.95: 0}
    for p in range(n_pop):
        k1, k2, k3, k4 = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(7), p), 4)
        images, sigma = _stamps(k2, EllipticityPrior(SIGMA_E).sample(k1, (n_gal,)), g, snr)
        _, idata = _stage1(images, sigma, k3)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", H.ReweightingWarning)
            post = H.shear_posterior(idata, EllipticityPrior(SIGMA_E), sigma_e=SIGMA_E, key=k4)
        for q in hits:
            lo, hi = post.interval(q).T
            hits[q] += int(np.sum((lo <= g) & (g <= hi)))
    for q, h in hits.items():
        rate, err = h / (2 * n_pop), math.sqrt(q * (1 - q) / (2 * n_pop))
        assert abs(rate - q) < 3 * err, (snr, q, rate, err)


# --------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------


def test_bad_input_raises_typed_errors():
    rng = np.random.default_rng(0)
    e = 0.3 * rng.standard_normal((5, 7, 2)).clip(-2, 2)
    prior = UniformDisk()
    with pytest.raises(ShapesShapeError, match="n_gal, K, 2"):
        H.interim_samples(e[..., 0], prior)
    with pytest.raises(ShapesShapeError, match="n_gal, K, 2"):
        H.interim_samples(e[0], prior)
    bad = e.copy()
    bad[1, 2, 0] = np.nan
    with pytest.raises(ShapesValueError, match="finite"):
        H.interim_samples(bad, prior)
    out = e.copy()
    out[2, 3] = [0.9, 0.9]
    with pytest.raises(ShapesValueError, match="unit disk"):
        H.interim_samples(out, prior)
    lw = np.zeros((5, 7))
    lw[2, 3] = -np.inf  # a zero-weight draw off the disk is ignored
    ok = H.interim_samples(out, prior, log_weights=lw)
    assert np.all(np.isfinite(np.asarray(ok.offset)[np.isfinite(lw)]))
    np.testing.assert_allclose(logsumexp(ok.log_weights, axis=-1), 0.0, atol=1e-12)
    with pytest.raises(ShapesShapeError, match="log_weights"):
        H.interim_samples(e, prior, log_weights=np.zeros((5, 6)))
    nanw = np.zeros((5, 7))
    nanw[0, 0] = np.nan
    with pytest.raises(ShapesValueError, match="NaN"):
        H.interim_samples(e, prior, log_weights=nanw)
    dead = np.zeros((5, 7))
    dead[4] = -np.inf
    with pytest.raises(ShapesValueError, match="all log_weights"):
        H.interim_samples(e, prior, log_weights=dead)
    with pytest.raises(ShapesValueError, match="interim prior"):
        H.interim_samples(e, lambda x: jnp.where(x[..., 0] > 0, 0.0, -jnp.inf))
    with pytest.raises(ShapesValueError, match="event_shape"):
        H.interim_samples(e, dist.Normal(0.0, 1.0))
    with pytest.raises(ShapesValueError, match="distribution over e or a callable"):
        H.interim_samples(e, 0.3)
    good = H.interim_samples(e, prior)
    with pytest.raises(ShapesValueError, match="sigma_e"):
        H.shear_laplace(good, None, sigma_e=-0.1)
    with pytest.raises(ShapesValueError, match="sigma_e"):
        H.shear_posterior(good, None, sigma_e=0.0)
    with pytest.raises(ShapesValueError, match="g_prior"):
        H.shear_posterior(good, None, g_prior=-1.0)
    with pytest.raises(ShapesValueError, match="event_shape"):
        H.shear_posterior(good, None, g_prior=dist.Normal(0.0, 0.1))
    with pytest.raises(ShapesValueError, match="num_samples"):
        H.shear_posterior(good, None, num_samples=0)
    with pytest.raises(ShapesValueError, match="shear_posterior"):
        H.shear_laplace(good, None, sigma_e=dist.Uniform(0.1, 0.5))
    with pytest.raises(ShapesValueError, match="order"):
        H.shear_moments(good, None, order=2)
    with pytest.raises(ShapesValueError, match="no prior="):
        H.joint_model(jnp.zeros((2, 10, 10)), noise_sigma=0.1, peak=1.0, prior=UniformDisk())
    with pytest.raises(ShapesShapeError, match="one value per galaxy"):
        H.joint_model(jnp.zeros((2, 10, 10)), noise_sigma=jnp.ones(3), peak=1.0)
