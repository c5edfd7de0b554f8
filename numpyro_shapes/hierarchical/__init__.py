r"""Hierarchical shear inference from per-galaxy posteriors (two-stage), and its joint check.

**Two-stage.** Each galaxy $i$ has data $d_i$ (its stamp) and posterior draws
$e_{ik}$, $k = 1..K$, of its (lensed) ellipticity under an *interim* prior $\pi$, with
normalised weights $w_{ik}$ ($\sum_k w_{ik} = 1$; $1/K$ for MCMC draws, importance weights for
``laplace-is``). For a constant shear $g$ and a population of intrinsic ellipticities
$p_s(e_s \mid \sigma_e)$ the lensed ellipticities have the density

$$
p(e \mid g, \sigma_e) = p_s\big(e_s(e, g) \mid \sigma_e\big)\left|\frac{\partial e_s}{\partial e}\right|,
\qquad e_s(e, g) = \mathrm{lens}(e, -g),\qquad
\left|\frac{\partial e_s}{\partial e}\right| = \left(\frac{1 - |g|^2}{1 + |g|^2 - 2\,\mathrm{Re}(g e^*)}\right)^3
$$

(:func:`~numpyro_shapes.shear.lensed_log_prob`). Since $p(e \mid d_i) \propto L_i(e)\,\pi(e)$,

$$
\frac{p(d_i \mid g, \sigma_e)}{p_\pi(d_i)} = \int p(e \mid d_i)\,\frac{p(e \mid g, \sigma_e)}{\pi(e)}\,de
\;\approx\; \hat L_i = \sum_k w_{ik}\, r_{ik}, \qquad r_{ik} = \frac{p(e_{ik} \mid g, \sigma_e)}{\pi(e_{ik})},
$$

and $p(g, \sigma_e \mid \{d_i\}) \propto p(g)\,p(\sigma_e) \prod_i \hat L_i$ (Schneider et al. 2015),
evaluated as $\ell_i = \operatorname{logsumexp}_k(\log w_{ik} + \log r_{ik})$.

**Finite-$K$ correction.** $\log\hat L_i$ is biased low by $\mathrm{Var}(\hat L_i)/2L_i^2$, which
depends on $g$: with $\pi$ equal to the population at $g = 0$, $r \equiv 1$ there and the bias
is a penalty $\propto |g|^2/K$ that shrinks $g$ towards zero (a multiplicative bias
$m \sim -\mathrm{Var}(\partial_g \log r)/(K F)$). With ``correct=True`` (the default) each term
gets the delta-method correction

$$
\ell_i = \log \hat L_i + \tfrac12 \hat V_i,\qquad \hat V_i = \sum_k (\tilde u_{ik} - w_{ik})^2,
\qquad \tilde u_{ik} = \frac{w_{ik} r_{ik}}{\hat L_i},
$$

the plug-in $\mathrm{Var}(\hat L_i)/\hat L_i^2$ (self-normalised importance sampling), which leaves a
bias $O(K^{-2})$; $0 \le \hat V_i < 1$, so the correction is bounded by half a nat per galaxy.

**Diagnostics.** The effective sample size of the reweighting of galaxy $i$ is
$\mathrm{ESS}_i = 1/\sum_k \tilde u_{ik}^2$ (compare $1/\sum_k w_{ik}^2$ of the interim draws).
The Monte Carlo error of the shear from the finite $K$ is propagated by the delta method: the
per-galaxy score $\hat s_i = \sum_k \tilde u_{ik} a_{ik}$, $a_{ik} = \nabla_\theta \log r_{ik}$,
has variance $V_i = \sum_k \tilde u_{ik}^2 (a_{ik} - \hat s_i)(a_{ik} - \hat s_i)^T$, so the
estimate moves by $C(\sum_i V_i)C$ with $C$ the posterior covariance. A
:class:`ReweightingWarning` is issued when some $\mathrm{ESS}_i$ falls below ``min_ess`` or this
error exceeds ``max_interim_error`` posterior standard deviations: the reweighting then needs
more interim draws (or an interim prior closer to the population).

**Summaries.** :func:`shear_posterior` samples the posterior with NUTS (ArviZ output);
:func:`shear_laplace` gives its mode and Laplace covariance by Newton's method;
:func:`shear_moments` its mean and covariance by Gauss–Hermite quadrature on the Laplace
approximation, free of sampler noise (the posterior has two or three dimensions).

**Joint.** :func:`joint_model` is one NumPyro model with $g$ (and optionally $\sigma_e$), the
per-galaxy intrinsic $e_{s,i} \sim p_s(\cdot \mid \sigma_e)$, $e_i = \mathrm{lens}(e_{s,i}, g)$ and
the pixel likelihood of :func:`~numpyro_shapes.models.galaxy_model`; sampled directly it is the
exact answer the two-stage result must reproduce (for small problems).

Everything is float64 (:func:`~numpyro_shapes.errors.require_x64`).

The package holds one idea per module: :mod:`.interim` (validated draws, the reweighted
likelihood, its diagnostics), :mod:`.priors` (priors on $g$ and $\sigma_e$), :mod:`.laplace`
(Newton mode and Laplace covariance), :mod:`.moments` (Gauss–Hermite posterior moments),
:mod:`.nuts` (the NumPyro model and its whitened NUTS posterior) and :mod:`.joint` (the
one-stage pixel model); each imports only those before it, and :mod:`._programs` caches the
compiled programs they share. Every name is importable from ``numpyro_shapes.hierarchical``.
"""

from . import interim, joint, laplace, moments, nuts, priors  # noqa: F401 (the modules, by name)
from .interim import (
    InterimSamples,
    Reweighting,
    ReweightingWarning,
    galaxy_log_likelihood,
    interim_samples,
    log_likelihood,
    reweighting,
)
from .joint import joint_model, joint_shear_posterior
from .laplace import ShearLaplace, shear_laplace
from .moments import ShearMoments, shear_moments
from .nuts import ShearPosterior, shear_model, shear_posterior

# the constants and private helpers, importable from the package as from the module it replaces
from .interim import COMPONENTS, Array  # noqa: F401
from ._programs import _RUNNERS, _cached  # noqa: F401
from .interim import _diagnostics_runner, _galaxy_diagnostics, _galaxy_ll, _interim_error, _interim_log_prob  # noqa: F401
from .interim import _is_arviz, _lensed_log_prob_prior, _log_likelihood, _log_ratio, _make_interim, _warn  # noqa: F401
from .joint import _per_galaxy  # noqa: F401
from .laplace import _laplace, _log_posterior_fn, _newton, _NewtonResult, _objective_runner  # noqa: F401
from .moments import _gauss_hermite_moments, _gauss_hermite_nodes, _values_runner  # noqa: F401
from .nuts import _flat_draws, _mcmc_for, _nuts_settings, _reweighting_group, _sigma_start, _summaries  # noqa: F401
from .nuts import _whitened_nuts, _whitening  # noqa: F401
from .priors import _check_g_prior, _check_sigma_e, _g_site, _log_g_prior, _population, _sigma_site  # noqa: F401

__all__ = [
    "ReweightingWarning",
    "InterimSamples",
    "interim_samples",
    "galaxy_log_likelihood",
    "log_likelihood",
    "Reweighting",
    "reweighting",
    "shear_model",
    "ShearPosterior",
    "shear_posterior",
    "ShearLaplace",
    "shear_laplace",
    "ShearMoments",
    "shear_moments",
    "joint_model",
    "joint_shear_posterior",
]
