r"""The two-stage shear model and its NUTS posterior, sampled in whitened coordinates.

:func:`shear_model` is the NumPyro model $p(g)\,p(\sigma_e)\prod_i \exp\ell_i(g, \sigma_e)$.
:func:`shear_posterior` samples it with NUTS in $z$, $\theta = \hat\theta + L z$, where
$\hat\theta$ and $LL^T$ are the Newton mode and Laplace covariance
(:func:`~numpyro_shapes.hierarchical.shear_laplace`): the sampler then sees a nearly standard
normal and needs little warmup.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from numpyro.distributions import Distribution
from numpyro.infer import MCMC, NUTS, init_to_uniform
from numpyro.infer.hmc import hmc
from numpyro.infer.util import log_density

from .._xla import jit
from ..errors import ShapesValueError, check_positive
from ..posterior import to_arviz
from ._programs import _cached
from .interim import COMPONENTS, InterimSamples, Reweighting, _interim_error, _log_likelihood, _warn, interim_samples, reweighting
from .laplace import _newton, _NewtonResult
from .priors import _check_g_prior, _check_sigma_e, _g_site, _log_g_prior, _sigma_site

Array = jax.Array


def shear_model(
    interim: InterimSamples,
    *,
    sigma_e: float | Distribution = 0.3,
    g_prior: float | Distribution | None = None,
    population: Callable[[Any], Distribution] | None = None,
    correct: bool = True,
    loc: Array | None = None,
    scale_tril: Array | None = None,
) -> None:
    r"""NumPyro model of a constant shear from reweighted per-galaxy draws.

    Sites: ``g`` (event shape ``(2,)``; flat on $|g| < 1$ by default), ``sigma_e`` when
    ``sigma_e`` is a distribution, and the factor ``reweighted_likelihood``
    $= \sum_i \ell_i(g, \sigma_e)$ (:func:`galaxy_log_likelihood`).

    With ``loc`` and ``scale_tril`` the same posterior is written in whitened coordinates:
    the latent site is ``z`` (flat on $\mathbb{R}^d$), $\theta = (g[, \sigma_e]) =
    \mathrm{loc} + L z$ are deterministic sites, and the priors and supports enter as factors
    (the affine map has a constant Jacobian, so the density of $\theta$ is unchanged). With
    ``loc``, $L$ the Laplace mode and Cholesky factor of the covariance, NUTS sees a nearly
    standard normal and needs little warmup; :func:`shear_posterior` does this.

    Args:
        interim: the draws (:func:`interim_samples`).
        sigma_e: the population's $\sigma_e$ (fixed) or its prior (latent site ``sigma_e``).
        g_prior: ``None`` (flat on the disk), a float $\tau$ (Gaussian $N(0, \tau^2 I)$ truncated
            to the disk) or a distribution on the disk.
        population: ``sigma_e -> distribution`` of $e_s$ (default ``EllipticityPrior``).
        correct: the finite-$K$ correction.
        loc: ``(d,)`` centre of the whitened coordinates ($d = 2$, or 3 with a latent $\sigma_e$).
        scale_tril: ``(d, d)`` lower-triangular scale of the whitened coordinates.
    """
    fit_sigma = isinstance(sigma_e, Distribution)
    if loc is None:
        g = _g_site(g_prior)
        s = _sigma_site(sigma_e)
    else:
        d = 3 if fit_sigma else 2
        z = numpyro.sample("z", dist.ImproperUniform(dist.constraints.real_vector, (), (d,)))
        theta = jnp.asarray(loc) + jnp.asarray(scale_tril) @ z
        g = numpyro.deterministic("g", theta[:2])
        lp = _log_g_prior(g_prior, g)
        if fit_sigma:
            s = numpyro.deterministic("sigma_e", theta[2])
            ok = sigma_e.support(s)
            lp = lp + jnp.where(ok, sigma_e.log_prob(jnp.where(ok, s, sigma_e.support.feasible_like(s))), -jnp.inf)
        else:
            s = sigma_e
        numpyro.factor("prior", lp)
        s = jnp.where(s > 0, s, 1.0) if fit_sigma else s
    numpyro.factor("reweighted_likelihood", jnp.sum(_log_likelihood(interim, g, s, population, correct)))


class ShearPosterior(NamedTuple):
    r"""Posterior of the shear (and $\sigma_e$).

    Attributes:
        idata: ArviZ data (``InferenceData`` on ArviZ 0.2x, ``xarray.DataTree`` on 1.x,
            see :func:`~numpyro_shapes.posterior.to_arviz`): ``posterior`` (``g`` with coordinate ``component`` =
            ``g1, g2``; ``sigma_e`` when latent; the joint model's ``e_s`` with a ``galaxy``
            dimension), ``sample_stats`` (NUTS: ``diverging``, ``accept_prob``, ``num_steps``,
            ``potential_energy``), and for the two-stage result ``reweighting`` (per galaxy
            ``ess``, ``ess_interim``, ``log_likelihood`` at the posterior mean).
        names: parameter names of ``mean``: ``("g1", "g2")`` or ``("g1", "g2", "sigma_e")``.
        mean: ``(d,)`` posterior mean.
        cov: ``(d, d)`` posterior covariance.
        mcmc_stderr: ``(d,)`` Monte Carlo error of ``mean`` from the chains (sd / sqrt(bulk ESS)).
        interim_stderr: ``(d,)`` error of ``mean`` from the finite number of interim draws
            (delta method; ``NaN`` for the joint model, which has none).
        ess: ``(n_gal,)`` reweighting ESS per galaxy at the posterior mean (``NaN`` for the joint model).
        n_low_ess: galaxies with ``ess < min_ess``.
        r_hat: ``(d,)`` split-$\hat R$.
    """

    idata: Any
    names: tuple
    mean: np.ndarray
    cov: np.ndarray
    mcmc_stderr: np.ndarray
    interim_stderr: np.ndarray
    ess: np.ndarray
    n_low_ess: int
    r_hat: np.ndarray

    @property
    def stderr(self) -> np.ndarray:
        """``(d,)`` posterior standard deviations."""
        return np.sqrt(np.diag(self.cov))

    def interval(self, prob: float = 0.68) -> np.ndarray:
        """``(d, 2)`` equal-tailed credible intervals from the draws."""
        flat = _flat_draws(self.idata, self.names)
        q = 0.5 * (1.0 - float(prob))
        return np.stack([np.quantile(flat, q, axis=0), np.quantile(flat, 1.0 - q, axis=0)], axis=-1)


def _flat_draws(idata, names) -> np.ndarray:
    post = idata.posterior
    g = np.asarray(post["g"].values).reshape(-1, 2)
    cols = [g]
    if "sigma_e" in names:
        cols.append(np.asarray(post["sigma_e"].values).reshape(-1, 1))
    return np.concatenate(cols, axis=1)


def _nuts_settings(num_warmup, num_samples, num_chains, target_accept_prob):
    for name, v in (("num_warmup", num_warmup), ("num_samples", num_samples), ("num_chains", num_chains)):
        if int(v) != v or int(v) < (0 if name == "num_warmup" else 1):
            raise ShapesValueError(f"{name} must be a positive integer, got {v!r}")
    if not 0.0 < float(target_accept_prob) < 1.0:
        raise ShapesValueError(f"target_accept_prob must be in (0, 1), got {target_accept_prob!r}")


def _mcmc_for(model, *, num_warmup, num_samples, num_chains, target_accept_prob, init_strategy, dense_mass, progress_bar):
    """A NumPyro ``MCMC`` object (``jit_model_args=True``), for :func:`joint_shear_posterior`
    and for ``shear_posterior(progress_bar=True)``."""
    kernel = NUTS(model, target_accept_prob=float(target_accept_prob), dense_mass=dense_mass, init_strategy=init_strategy)
    return MCMC(kernel, num_warmup=int(num_warmup), num_samples=int(num_samples), num_chains=int(num_chains),
                chain_method="sequential", progress_bar=progress_bar, jit_model_args=True)


def _whitened_nuts(potential_gen, *, d, num_warmup, num_samples, num_chains, target_accept_prob):
    r"""``run(key, *args) -> (z, diverging, accept_prob, num_steps, potential_energy)``, each
    ``(num_chains, num_samples, ...)``: NumPyro's NUTS kernel (``numpyro.infer.hmc.hmc``, the
    functional form of ``NUTS``) on ``potential_gen(*args)`` over $z \in \mathbb{R}^d$, dense mass
    matrix adapted from the identity, chains started uniformly in $|z_j| < 1$ (at $z = 0$, the
    mode, where that start has no finite potential) and run one after the other (``lax.map``).

    One jitted program, compiled once per settings and argument shapes and reused by later
    calls, because ``MCMC.run`` compiles and keeps a new sampling loop at every call, which a
    study of many populations in one process cannot afford (``docs/hierarchical.md``, "Repeated
    calls: one compilation")."""
    init_kernel, sample_kernel = hmc(potential_fn_gen=potential_gen, algo="NUTS")

    def run(key, *args):
        def chain(kc):
            k0, k1 = jax.random.split(kc)
            z0 = jax.random.uniform(k0, (d,), minval=-1.0, maxval=1.0)
            z0 = jnp.where(jnp.isfinite(potential_gen(*args)(z0)), z0, jnp.zeros(d))
            state = init_kernel(z0, num_warmup, target_accept_prob=target_accept_prob, dense_mass=True,
                                model_args=args, rng_key=k1)

            def step(st, _):
                st = sample_kernel(st, model_args=args)
                return st, (st.z, st.diverging, st.accept_prob, st.num_steps, st.potential_energy)

            # warm-up and sampling in one scan (the kernel adapts while its iteration count is
            # below num_warmup), so that the NUTS transition is traced and compiled once
            out = jax.lax.scan(step, state, None, length=num_warmup + num_samples)[1]
            return jax.tree_util.tree_map(lambda x: x[num_warmup:], out)

        return jax.lax.map(chain, jax.random.split(key, num_chains))

    return jit(run)


def _summaries(samples: dict, extra: dict, names: tuple, extra_posterior: dict | None = None):
    """``(groups, mean, cov, mcmc_stderr, r_hat)`` from a finished run's draws and sampler
    statistics, each ``(chain, draw, ...)``: ``groups`` are the ``posterior`` and
    ``sample_stats`` ``xarray.Dataset`` s (made ArviZ data by
    :func:`~numpyro_shapes.posterior.to_arviz`, which works on ArviZ 0.2x and 1.x)."""
    import arviz as az
    import xarray as xr

    g = np.asarray(samples["g"])  # (chain, draw, 2)
    cd = {"chain": np.arange(g.shape[0]), "draw": np.arange(g.shape[1])}
    post = {"g": (("chain", "draw", "component"), g)}
    coords = {**cd, "component": list(COMPONENTS)}
    if "sigma_e" in names:
        post["sigma_e"] = (("chain", "draw"), np.asarray(samples["sigma_e"]))
    for k, v in (extra_posterior or {}).items():
        a = np.asarray(samples[v])  # (chain, draw, galaxy, 2)
        post[k] = (("chain", "draw", "galaxy", "e_component"), a)
        coords.update(galaxy=np.arange(a.shape[2]), e_component=["e1", "e2"])
    stats = {k: (("chain", "draw"), np.asarray(extra[k])) for k in ("diverging", "accept_prob", "num_steps", "potential_energy") if k in extra}
    groups = {"posterior": xr.Dataset(post, coords=coords), "sample_stats": xr.Dataset(stats, coords=cd)}
    theta = [g[..., 0], g[..., 1]] + ([np.asarray(samples["sigma_e"])] if "sigma_e" in names else [])
    chains = np.stack(theta, axis=-1)  # (chain, draw, d)
    flat = chains.reshape(-1, len(names))
    mean = flat.mean(axis=0)
    cov = np.atleast_2d(np.cov(flat, rowvar=False))
    ds = xr.Dataset({"x": (("chain", "draw", "param"), chains)}, coords={"param": list(names)})
    ess = np.asarray(az.ess(ds)["x"], dtype=float)
    rhat = np.asarray(az.rhat(ds)["x"], dtype=float) if g.shape[0] > 1 else np.full(len(names), np.nan)
    mc = np.sqrt(np.diag(cov) / ess)
    return groups, mean, cov, mc, rhat


def shear_posterior(
    samples: Any,
    interim_prior: Any,
    *,
    log_weights: Array | None = None,
    sigma_e: float | Distribution = 0.3,
    g_prior: float | Distribution | None = None,
    population: Callable[[Any], Distribution] | None = None,
    correct: bool = True,
    key: Array | None = None,
    num_warmup: int = 300,
    num_samples: int = 500,
    num_chains: int = 2,
    target_accept_prob: float = 0.8,
    min_ess: float = 10.0,
    max_interim_error: float = 0.25,
    progress_bar: bool = False,
) -> ShearPosterior:
    r"""Posterior of a constant shear from per-galaxy draws under an interim prior (NUTS).

    $p(g, \sigma_e \mid \{d_i\}) \propto p(g)\,p(\sigma_e)\prod_i \sum_k w_{ik}\,
    p(e_{ik} \mid g, \sigma_e)/\pi(e_{ik})$ (see the module docstring), sampled with NumPyro's
    NUTS on :func:`shear_model` in whitened coordinates: a Newton run (:func:`shear_laplace`)
    gives the mode and Laplace covariance, NUTS samples $z$ with $\theta = \hat\theta + L z$
    (dense mass matrix adapted from the identity, chains started uniformly in $|z_j| < 1$), so
    a short warmup suffices and the cost is a fixed number of likelihood gradients, each linear
    in the number of draws $n_\mathrm{gal} K$. The chains run in one jitted program (NumPyro's
    functional ``hmc`` kernel in a ``lax.scan``): repeated calls with the same settings and data
    shapes reuse one compilation and compile nothing more (NumPyro's ``MCMC.run`` compiles and
    keeps a new loop at every call; see ``docs/hierarchical.md``).

    Args:
        samples: ``(n_gal, K, 2)`` draws, ArviZ data from :func:`numpyro_shapes.posterior.sample`,
            or an :class:`InterimSamples` (then ``interim_prior`` and ``log_weights`` are not used).
        interim_prior: the prior of the draws (distribution or callable), see :func:`interim_samples`.
        log_weights: ``(n_gal, K)`` log weights of the draws (default equal).
        sigma_e: population $\sigma_e$, fixed (float) or a prior distribution (then inferred).
        g_prior: ``None`` (flat on $|g| < 1$), a float $\tau$ (Gaussian), or a distribution.
        population: ``sigma_e -> distribution`` of $e_s$ (default ``EllipticityPrior``).
        correct: the finite-$K$ correction of $\log\hat L_i$ (see the module docstring).
        key: PRNG key (default ``PRNGKey(0)``).
        num_warmup: NUTS warmup (adaptation) steps per chain.
        num_samples: NUTS draws kept per chain.
        num_chains: chains (run one after the other).
        target_accept_prob: NUTS target acceptance probability.
        min_ess: warn when a galaxy's reweighting ESS at the posterior mean is below it.
        max_interim_error: warn when the interim Monte Carlo error exceeds this many posterior sd.
        progress_bar: NumPyro's progress bar; runs NumPyro's ``MCMC`` instead of the jitted loop
            (same sampler and settings, but it compiles its loop again at every call).

    Returns:
        :class:`ShearPosterior`.

    Warns:
        ReweightingWarning: too few interim draws (see ``min_ess``, ``max_interim_error``).

    Raises:
        ShapesShapeError, ShapesValueError: bad draws, weights or settings (see :func:`interim_samples`).
        ShapesPrecisionError: x64 is off.
    """
    interim = samples if isinstance(samples, InterimSamples) else interim_samples(samples, interim_prior, log_weights=log_weights)
    _check_sigma_e(sigma_e)
    _check_g_prior(g_prior)
    _nuts_settings(num_warmup, num_samples, num_chains, target_accept_prob)
    check_positive("min_ess", min_ess)
    check_positive("max_interim_error", max_interim_error)
    key = jax.random.PRNGKey(0) if key is None else key
    fit_sigma = isinstance(sigma_e, Distribution)
    names = COMPONENTS + (("sigma_e",) if fit_sigma else ())

    # Laplace preconditioning: NUTS runs in z with theta = mode + L z
    gp_newton = g_prior if (g_prior is None or not isinstance(g_prior, Distribution)) else None
    sig0 = _sigma_start(sigma_e)
    nt = _newton(interim, sigma_e=sig0, fit_sigma_e=fit_sigma, g_prior=gp_newton, population=population, correct=correct)
    loc, tril = _whitening(nt)

    fields = ("diverging", "accept_prob", "num_steps", "potential_energy")
    if progress_bar:  # NumPyro's MCMC, for its progress bar (compiles its loop at every call)
        def model(data, m, lt):
            shear_model(data, sigma_e=sigma_e, g_prior=g_prior, population=population, correct=correct, loc=m, scale_tril=lt)

        mcmc = _mcmc_for(model, num_warmup=num_warmup, num_samples=num_samples, num_chains=num_chains,
                         target_accept_prob=target_accept_prob, init_strategy=init_to_uniform(radius=1.0), dense_mass=True,
                         progress_bar=True)
        mcmc.run(key, interim, loc, tril, extra_fields=fields)
        samples, extra = mcmc.get_samples(group_by_chain=True), mcmc.get_extra_fields(group_by_chain=True)
    else:
        cacheable = not fit_sigma and not isinstance(g_prior, Distribution)
        settings = dict(d=len(names), num_warmup=int(num_warmup), num_samples=int(num_samples), num_chains=int(num_chains),
                        target_accept_prob=float(target_accept_prob))
        if cacheable:  # sigma_e and the Gaussian width of g are arguments: one program serves every value
            def potential_gen(data, s, t, m, lt):
                kw = dict(sigma_e=s, g_prior=t, population=population, correct=correct, loc=m, scale_tril=lt)
                return lambda z: -log_density(shear_model, (data,), kw, {"z": z})[0]

            tau = None if g_prior is None else jnp.asarray(float(g_prior))
            args = (interim, jnp.asarray(float(sigma_e)), tau, loc, tril)
            ck = ("nuts", interim.e.shape, g_prior is None, population, bool(correct), tuple(sorted(settings.items())))
            run = _cached(ck, lambda: _whitened_nuts(potential_gen, **settings))
        else:  # a prior distribution closed over: a program for this call (freed with it)
            def potential_gen(data, m, lt):
                kw = dict(sigma_e=sigma_e, g_prior=g_prior, population=population, correct=correct, loc=m, scale_tril=lt)
                return lambda z: -log_density(shear_model, (data,), kw, {"z": z})[0]

            args = (interim, loc, tril)
            run = _whitened_nuts(potential_gen, **settings)
        z, div, acc, nsteps, pe = (np.asarray(a) for a in run(key, *args))
        theta = np.asarray(loc) + z @ np.asarray(tril).T  # (chain, draw, d)
        samples = {"g": theta[..., :2], **({"sigma_e": theta[..., 2]} if fit_sigma else {})}
        extra = dict(zip(fields, (div, acc, nsteps, pe)))
    groups, mean, cov, mc, rhat = _summaries(samples, extra, names)

    sig_at = mean[2] if fit_sigma else float(sigma_e)
    rw = reweighting(interim, jnp.asarray(mean[:2]), sig_at, fit_sigma_e=fit_sigma, population=population, correct=correct)
    ierr = _interim_error(rw, cov)
    ess = np.asarray(rw.ess)
    n_low = int(np.sum(ess < min_ess))
    groups["reweighting"] = _reweighting_group(rw)
    groups["posterior"].attrs.update(method="two-stage", correct=int(bool(correct)), n_gal=interim.n_gal, n_draws=int(interim.e.shape[1]))
    idata = to_arviz(groups)
    _warn(n_low, interim.n_gal, min_ess, ierr, np.sqrt(np.diag(cov)), max_interim_error, names)
    return ShearPosterior(idata, names, mean, cov, mc, ierr, ess, n_low, rhat)


def _sigma_start(sigma_e: Any) -> float:
    """Fixed sigma_e, or a starting value inside the support of its prior (the prior's mean if finite)."""
    if not isinstance(sigma_e, Distribution):
        return float(sigma_e)
    try:
        m = float(sigma_e.mean)
    except Exception:  # noqa: BLE001 - distributions without a mean
        m = float("nan")
    if np.isfinite(m) and m > 0 and bool(sigma_e.support(jnp.asarray(m))):
        return m
    return 0.3


def _whitening(nt: "_NewtonResult") -> tuple[Array, Array]:
    """``(loc, L)`` from a Newton result: the mode and the Cholesky factor of its covariance
    (eigenvalues clipped positive; a small isotropic scale where the Newton run failed)."""
    d = nt.theta.shape[0]
    cov = 0.5 * (nt.cov + nt.cov.T)
    if not (np.all(np.isfinite(cov)) and np.all(np.isfinite(nt.theta))):
        return jnp.zeros(d).at[2:].set(0.3), 0.05 * jnp.eye(d)
    w, v = np.linalg.eigh(cov)
    w = np.clip(w, max(w.max(), 1e-300) * 1e-8, None)
    return jnp.asarray(nt.theta), jnp.asarray(np.linalg.cholesky((v * w) @ v.T))


def _reweighting_group(rw: Reweighting):
    import xarray as xr

    return xr.Dataset(
        {
            "ess": ("galaxy", np.asarray(rw.ess)),
            "ess_interim": ("galaxy", np.asarray(rw.ess_interim)),
            "log_likelihood": ("galaxy", np.asarray(rw.log_likelihood)),
        },
        coords={"galaxy": np.arange(rw.ess.shape[0])},
        attrs={"description": "per-galaxy reweighting diagnostics at the posterior mean"},
    )
