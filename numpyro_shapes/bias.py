r"""Analytic noise bias of the MLE/MAP, read off the model itself, to second order.

For a likelihood of $N_\mathrm{pix}$ independent Gaussian pixels with means $\mu_p(\theta)$ and
standard deviations $\sigma_p$, the first-order (Cox–Snell) bias of the MLE is

$$
b_i = \tfrac12 F^{-1}_{ij} F^{-1}_{km} \left(K_{jkm} + 2 J_{k,jm}\right),
$$

with total (not per-observation) expectations at the true parameters,

$$
F_{jk} = \sum_p \frac{\mu_{p,j}\,\mu_{p,k}}{\sigma_p^2},\quad
K_{jkm} = \mathbb E\,\partial^3_{jkm} L = -\sum_p \frac{\mu_{p,jk}\mu_{p,m} + \mu_{p,jm}\mu_{p,k} + \mu_{p,km}\mu_{p,j}}{\sigma_p^2},\quad
J_{k,jm} = \mathbb E\,\partial_k L\,\partial^2_{jm}L = \sum_p \frac{\mu_{p,k}\,\mu_{p,jm}}{\sigma_p^2},
$$

so $K_{jkm} = -3J_{(k,jm)}$ symmetrised (the paper's $\bar K = -3\bar J$ in one dimension) and,
because $F^{-1}_{km}$ is symmetric, two of the three terms cancel:

$$
b_i = -\tfrac12\, F^{-1}_{ij} \sum_p \frac{\mu_{p,j}}{\sigma_p^2}\, F^{-1}_{km}\,\mu_{p,km} .
$$

In one dimension this is $b = -\sum_p \mu'_p\mu''_p/\sigma_p^2 \,/\, (2F^2)$. A prior
$L_p = \log p(\theta)$ moves the mode of $L + L_p$ by, to the same order,
$b^{\mathrm{prior}} = F^{-1}\nabla L_p$ (in 1-D the paper's $L_p'/(n\bar F)$).

Two independent routes are implemented and tested against each other to 1e-12:

* ``method="gaussian"``: the closed form above, from derivatives of the observation site's
  mean (read from a NumPyro trace);
* ``method="loglik"``: the Cox–Snell tensors from derivatives of the model's own log
  likelihood $L(\theta, d)$: $K = \partial^3_\theta L$ at $d = \mu(\theta)$ (exact, $\partial^3 L$
  is affine in $d$) and $J_{k,jm} = \sum_p \sigma_p^2\,\partial_{d_p}\partial_k L\;\partial_{d_p}\partial^2_{jm} L$.

**Second order** (one free parameter, :func:`second_order_bias`): with the pixel sums
$S_{ab} = \sum_p \mu^{(a)}_p\mu^{(b)}_p/\sigma_p^2$ ($F = S_{11}$) and $\ell_k = L_p^{(k)}$,

$$
\begin{aligned}
b^{(2)} &= \frac{1}{F^3}\Big[\tfrac14 S_{23} - \tfrac18 S_{14}\Big]
  + \frac{S_{12}S_{13} - \tfrac34 S_{12}S_{22}}{F^4} - \frac{9 S_{12}^3}{8F^5},\\
b^{(1)}[b^{(1)}] &= \frac{1}{F^3}\Big[-\tfrac14 S_{14} - \tfrac34 S_{23}\Big]
  + \frac{13\,S_{12}(S_{13}+S_{22})}{4F^4} - \frac{7S_{12}^3}{F^5},\\
F^3 b^{(2)}_p &= \ell_1\ell_2 F + \tfrac12\ell_3 F - \ell_1 S_{13} - \tfrac12\ell_1 S_{22}
  + \tfrac92\ell_1 S_{12}^2/F - \tfrac32\ell_1^2 S_{12} - \tfrac52\ell_2 S_{12},\\
F^3 b^{(1)}[b^{(1)}]_p &= \ell_1\ell_2 F + \tfrac12\ell_3 F - \tfrac32\ell_1(S_{13}+S_{22})
  + 7\ell_1 S_{12}^2/F - 2\ell_1^2 S_{12} - \tfrac52\ell_2 S_{12},
\end{aligned}
$$

so that $\mathbb E\hat\beta - \beta = b^{(1)} + b^{(1)}_p + b^{(2)} + b^{(2)}_p + O(\nu^{-6})$ and
$\mathbb E\, b(\hat\beta) = b + b^{(1)}[b^{(1)}] + b^{(1)}[b^{(1)}]_p + O(\nu^{-6})$, with
$b^{(1)}[b^{(1)}] = b'b + \tfrac12 b''/F$. The derivations, and the two places where the
paper's printed forms differ, are on the Derivations page.
"""

from __future__ import annotations

import re
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from jax.experimental import jet
from jax.flatten_util import ravel_pytree
from numpyro import handlers

from ._autodiff import derivatives, pruned
from ._linalg import spd_inv, spd_solve
from ._xla import jit, opt_level_for
from .distributions import UniformDisk
from .expansion import SPAN_ORDER, expected_mode_series, n_distinct_multi_indices
from .errors import ShapesValueError, check_integer, check_positive, require_x64
from .fit import MapFit, _fit_with, _freeze, _Ref, _split_distributions, _stable_key, gaussian_observation, map_chunks
from .fit.api import _model_kwargs
from .fit.per_galaxy import check_per_galaxy, per_galaxy_leaves, row_kwargs, split_per_galaxy, take_kwargs
from .models import FREE_CHOICES
from .render import gaussian_continuum

__all__ = [
    "BiasTerms",
    "PixelSums",
    "SecondOrderTerms",
    "ConvergenceSNR",
    "Corrected",
    "GlobalBias",
    "GlobalCorrected",
    "noise_bias",
    "second_order_bias",
    "nu_min",
    "correct",
    "global_bias",
    "correct_global",
    "continuum_galaxy_model",
    "observation_site",
    "first_order_gaussian",
    "pixel_sums",
    "second_order_gaussian",
    "MultivariateSecondOrder",
    "multivariate_second_order",
    "second_order_expansion",
    "cox_snell",
    "fit_and_correct",
]


@jax.tree_util.register_static
class ParamNames(tuple):
    """Flattened parameter names, static in a pytree (no leaves): results holding them, such
    as :class:`BiasTerms`, pass through ``jax.vmap`` and ``jax.jit``."""


class BiasTerms(NamedTuple):
    """First-order bias terms at given parameters (flattened parameter order).

    Attributes:
        first_order: ``(k,)`` Cox–Snell noise bias of the MLE, $b^{(1)}$.
        prior: ``(k,)`` prior-induced shift of the MAP, $F^{-1}\\nabla L_p$ (zero for a flat prior).
        fisher: ``(k, k)`` Fisher information $F$.
        names: flattened parameter names (:class:`ParamNames`: static, so the result vmaps).
    """

    first_order: jax.Array
    prior: jax.Array
    fisher: jax.Array
    names: tuple

    @property
    def total(self) -> jax.Array:
        """$b^{(1)} + F^{-1}\\nabla L_p$: the first-order bias of the MAP."""
        return self.first_order + self.prior


class PixelSums(NamedTuple):
    r"""Weighted sums of products of mean derivatives, $S_{ab} = \sum_p \mu^{(a)}_p\mu^{(b)}_p/\sigma_p^2$.

    Every Gaussian-noise bias term through second order is a rational function of these
    (Isserlis: the random parts $Z_a = \sum_p r_p\mu^{(a)}_p/\sigma_p^2$ of $L^{(a)}$ are jointly
    Gaussian with covariance $S_{ab}$). $S_{00}$ is the squared S/N of the model itself.
    In the paper's notation $n\bar F = S_{11}$, $n\bar K = -3S_{12} = -3n\bar J$,
    $n\bar P = S_{22}$, $n\bar R = S_{23}$, $n\bar M = -(4S_{13} + 3S_{22})$,
    $n\bar Q = -5(S_{14} + 2S_{23})$.
    """

    s00: jax.Array
    s11: jax.Array
    s12: jax.Array
    s13: jax.Array
    s22: jax.Array
    s14: jax.Array
    s23: jax.Array


class SecondOrderTerms(NamedTuple):
    r"""One-parameter bias terms through $O(\nu^{-4})$ (all arrays: jit/vmap-able).

    Attributes:
        first_order: $b^{(1)} = -S_{12}/2F^2$ (MLE noise bias, $\propto\nu^{-2}$).
        prior: $b^{(1)}_p = L_p'/F$ (prior shift of the MAP, $\propto\nu^{-2}$).
        intrinsic: $b^{(2)}$, the intrinsic second-order noise bias ($\propto\nu^{-4}$).
        intrinsic_prior: $b^{(2)}_p$, its prior-induced part for the MAP.
        bias_on_bias: $b^{(1)}[b^{(1)}]$, the bias of $b^{(1)}(\hat\beta)$ as an estimate of
            $b^{(1)}(\beta)$ (noise part).
        bias_on_bias_prior: $b^{(1)}[b^{(1)}]_p$, its prior-induced part.
        fisher: $F = S_{11}$.
        sums: the :class:`PixelSums`.
        log_prior_derivs: ``(3,)`` $(L_p', L_p'', L_p''')$ at the parameter.
    """

    first_order: jax.Array
    prior: jax.Array
    intrinsic: jax.Array
    intrinsic_prior: jax.Array
    bias_on_bias: jax.Array
    bias_on_bias_prior: jax.Array
    fisher: jax.Array
    sums: PixelSums
    log_prior_derivs: jax.Array

    first_total = property(lambda self: self.first_order + self.prior, doc=r"$b^{(1)} + b^{(1)}_p$: first-order bias of the mode.")
    second_total = property(lambda self: self.intrinsic + self.intrinsic_prior, doc=r"$b^{(2)} + b^{(2)}_p$: intrinsic second-order bias of the mode.")
    bias_on_bias_total = property(lambda self: self.bias_on_bias + self.bias_on_bias_prior, doc=r"$b^{(1)}[b^{(1)}] + b^{(1)}[b^{(1)}]_p$.")

    @property
    def residual_first_corrected(self) -> jax.Array:
        r"""Bias of $\hat\beta^{(1)} = \hat\beta - b(\hat\beta)$ to $O(\nu^{-4})$: intrinsic minus bias-on-bias."""
        return self.second_total - self.bias_on_bias_total

    @property
    def correction(self) -> jax.Array:
        r"""What the second-order transform subtracts: $b^{(1)} + b^{(2)} - b^{(1)}[b^{(1)}]$ (prior parts included)."""
        return self.first_total + self.residual_first_corrected


class MultivariateSecondOrder(NamedTuple):
    r"""Bias terms of the mode through $O(\nu^{-4})$ for any number $k$ of free parameters.

    The multivariate generalisation of :class:`SecondOrderTerms` (same names, ``(k,)`` arrays
    in the flattened parameter order; it equals that class's terms when $k = 1$). From
    :func:`second_order_expansion`: $\mathbb E\,\hat\theta - \theta = b^{(1)} + b^{(1)}_p
    + b^{(2)} + b^{(2)}_p + O(\nu^{-6})$ and $\mathbb E\, b(\hat\theta) = b + b^{(1)}[b^{(1)}]
    + b^{(1)}[b^{(1)}]_p + O(\nu^{-6})$ for $b = b^{(1)} + b^{(1)}_p$.

    Attributes:
        first_order: $b^{(1)}$, the Cox–Snell bias of the MLE.
        prior: $b^{(1)}_p = F^{-1}\nabla L_p$.
        intrinsic: $b^{(2)}$, the MLE's intrinsic second-order bias.
        intrinsic_prior: $b^{(2)}_p$, what the prior adds to it for the MAP.
        bias_on_bias: $b^{(1)}[b^{(1)}] = \nabla b^{(1)}\, b^{(1)} + \tfrac12 \nabla^2 b^{(1)} : F^{-1}$.
        bias_on_bias_prior: the same for $b^{(1)} + b^{(1)}_p$, minus the noise part.
        fisher: ``(k, k)`` $F$.
    """

    first_order: jax.Array
    prior: jax.Array
    intrinsic: jax.Array
    intrinsic_prior: jax.Array
    bias_on_bias: jax.Array
    bias_on_bias_prior: jax.Array
    fisher: jax.Array

    first_total = SecondOrderTerms.first_total
    second_total = SecondOrderTerms.second_total
    bias_on_bias_total = SecondOrderTerms.bias_on_bias_total
    residual_first_corrected = SecondOrderTerms.residual_first_corrected
    correction = SecondOrderTerms.correction


# --------------------------------------------------------------------------------------
# Reading the model
# --------------------------------------------------------------------------------------


def _trace(model, params, _obs: str | None = None, **model_kwargs):
    """Trace of ``model`` at ``params``. The unobserved site ``_obs`` (the data: ``image`` is not
    passed) gets a zero placeholder instead of a random draw: nothing here uses its value, and
    drawing it would put the sampler (e.g. ``jax.random.poisson``) under every derivative."""

    def value(msg):
        if msg["type"] != "sample":
            return None
        if msg["name"] in params:
            return params[msg["name"]]
        if msg["name"] == _obs and msg["value"] is None:
            return jnp.zeros(msg["fn"].shape(msg["kwargs"].get("sample_shape", ())))
        return None

    return handlers.trace(handlers.seed(handlers.substitute(model, substitute_fn=value), jax.random.PRNGKey(0))).get_trace(**model_kwargs)


#: Mean, sigma and mask weights of the Gaussian observation site (from a trace); shared with
#: the fast fitting path.
observation_site = gaussian_observation


def _latent_names(tr, obs_site):
    return sorted(k for k, s in tr.items() if s["type"] == "sample" and not s["is_observed"] and k != obs_site)


class _View(NamedTuple):
    """The model as functions of its flattened latent parameters (closures; one configuration)."""

    mean: Callable  # flat -> (P,) mean of the observation site (whitened for correlated noise)
    weight: jax.Array  # (P,) mask / sigma^2 (ones after whitening; 1/mu0 for Poisson)
    log_prior: Callable  # flat -> sum of the latent sites' log densities
    noise: str = "gaussian"  # "gaussian" (independent or whitened) or "poisson"
    loglik: Callable | None = None  # (flat, d) -> log likelihood (of the whitened data), for Cox-Snell
    variance: jax.Array | None = None  # (P,) Var d_p at the parameter
    flat_prior: bool = False  # every latent density is constant on its support (an MLE)


#: Latent distributions whose log density is constant on the support: their derivatives vanish.
_FLAT_PRIORS = (UniformDisk, dist.Uniform, dist.ImproperUniform)


def _has_flat_prior(tr, latent) -> bool:
    return all(isinstance(_unwrap_plain(tr[k]["fn"]), _FLAT_PRIORS) for k in latent)


def _unwrap_plain(fn):
    """Strip ``Independent`` / ``ExpandedDistribution`` wrappers (no mask) from a site's distribution."""
    while isinstance(fn, (dist.Independent, dist.ExpandedDistribution)):
        fn = fn.base_dist
    return fn


def _noise_kind(model, params, obs_site, kwargs) -> str:
    """``"gaussian"`` (Normal, masked or not), ``"correlated"`` (MultivariateNormal) or ``"poisson"``."""
    tr = _trace(model, params, obs_site, **kwargs)
    if obs_site not in tr:
        raise ShapesValueError(f"model has no site {obs_site!r}; sites: {sorted(tr)}")
    fn = _unwrap_plain(tr[obs_site]["fn"])
    if isinstance(fn, dist.MultivariateNormal):
        return "correlated"
    if isinstance(fn, dist.Poisson):
        return "poisson"
    return "gaussian"  # observation_site raises a typed error for anything else


def _view(model, latent, unravel, flat0, obs_site, kwargs, flat_prior: bool = False) -> _View:
    def log_prior_of_trace(tf):
        t = _trace(model, unravel(tf), obs_site, **kwargs)
        return sum(jnp.sum(t[k]["fn"].log_prob(t[k]["value"])) for k in latent)

    # the trace also renders the image, which the prior does not use: drop it before differentiating
    log_prior = pruned(log_prior_of_trace, flat0)

    def site(tf):
        return _unwrap_plain(_trace(model, unravel(tf), obs_site, **kwargs)[obs_site]["fn"])

    kind = _noise_kind(model, unravel(flat0), obs_site, kwargs)
    if kind == "correlated":
        # d ~ N(mu, L L^T): L^{-1} d ~ N(L^{-1} mu, I), so the whitened mean with unit weights is
        # the same likelihood with independent pixels; every Gaussian formula applies unchanged
        tril = site(flat0).scale_tril

        def whitened(tf):
            return jax.scipy.linalg.solve_triangular(tril, site(tf).loc, lower=True).ravel()

        def white_loglik(tf, d):
            return -0.5 * jnp.sum((d - whitened(tf)) ** 2)

        ones = jnp.ones(tril.shape[-1])
        return _View(whitened, ones, log_prior, "gaussian", white_loglik, ones, flat_prior)
    if kind == "poisson":
        mu0 = site(flat0).rate.ravel()

        def rate(tf):
            return site(tf).rate.ravel()

        def loglik(tf, d):  # Poisson, up to the d-only term: affine in d
            return jnp.sum(d * jnp.log(rate(tf)) - rate(tf))

        return _View(rate, 1.0 / mu0, log_prior, "poisson", loglik, mu0, flat_prior)

    _, scale, w, _ = observation_site(model, unravel(flat0), obs_site, **kwargs)

    def mean(tf):
        return observation_site(model, unravel(tf), obs_site, **kwargs)[0].ravel()

    weight = (w / scale**2).ravel()

    def gaussian_loglik(tf, d):
        return -0.5 * jnp.sum(weight * (d - mean(tf)) ** 2)

    variance = jnp.where(weight > 0, 1.0 / jnp.where(weight > 0, weight, 1.0), 0.0)
    return _View(mean, weight, log_prior, "gaussian", gaussian_loglik, variance, flat_prior)


def _taylor(f: Callable, t0: jax.Array, order: int) -> jax.Array:
    """``[f(t0), f'(t0), ..., f^(order)(t0)]`` for ``f: R -> R^P``.

    Taylor mode (``jax.experimental.jet``, one pass) unless ``f`` uses a primitive jet has no
    rule for, ``lax.pow`` (its jet rule goes through ``log x``: NaN for ``x < 0``) or a
    ``custom_jvp`` function (jet does not take them; the renderer's own derivative rule makes
    nested ``jacfwd`` the faster route anyway); then nested ``jacfwd``.
    """
    if not re.search(r"\bpow\b|custom_jvp_call", str(jax.make_jaxpr(f)(t0))):
        try:
            y0, ys = jet.jet(f, (t0,), ((jnp.ones_like(t0),) + (jnp.zeros_like(t0),) * (order - 1),))
            return jnp.stack([y0, *ys])
        except (KeyError, NotImplementedError):  # a primitive without a jet rule
            pass
    return jnp.stack(derivatives(f, t0, order))


def cox_snell(loglik: Callable, flat0: jax.Array, mu0: jax.Array, variance: jax.Array) -> tuple[jax.Array, jax.Array]:
    r"""Multivariate Cox–Snell bias $b_i = \tfrac12 F^{-1}_{ij}F^{-1}_{km}(K_{jkm} + 2J_{k,jm})$ from a log likelihood.

    For a likelihood that is affine in the data $d$ (Gaussian with known covariance, Poisson,
    any exponential family in its natural statistic) with independent pixels,
    $F = -\partial^2 L$ and $K = \partial^3 L$ at $d = \mathbb E d = \mu$ exactly, and
    $J_{k,jm} = \sum_p \mathrm{Var}(d_p)\,\partial_{d_p}\partial_k L\;\partial_{d_p}\partial^2_{jm}L$.

    Args:
        loglik: ``(theta, d) -> L``.
        flat0: ``(k,)`` the parameter.
        mu0: ``(P,)`` $\mathbb E d$ at ``flat0``.
        variance: ``(P,)`` $\mathrm{Var}\,d_p$ at ``flat0`` (0 for masked pixels).

    Returns:
        tuple: ``(b, F)``.
    """
    _, _, d2l, k3 = derivatives(lambda tf: loglik(tf, mu0), flat0, 3)  # E d3L = d3L at d = mu
    fisher = -d2l
    # d_{d_p} of L at d = mu (reverse mode over the data), then its theta-derivatives by forward
    # mode: k tangents instead of P
    dl_dd = lambda tf: jax.grad(loglik, argnums=1)(tf, mu0)  # noqa: E731  (P,)
    _, dk, djm = derivatives(dl_dd, flat0, 2)  # (P, k): d_{d_p} d_k L; (P, k, k): d_{d_p} d^2_{jm} L
    jkjm = jnp.einsum("p,pk,pjm->kjm", variance, dk, djm)  # J_{k,jm}
    finv = jnp.linalg.inv(fisher)
    b = 0.5 * jnp.einsum("ij,km,jkm->i", finv, finv, k3 + 2.0 * jnp.transpose(jkjm, (1, 0, 2)))
    return b, fisher


def _first_order_core(view: _View, flat0, method: str):
    if view.noise == "poisson" or method == "loglik":
        b, fisher = cox_snell(view.loglik, flat0, view.mean(flat0), view.variance)
    else:
        _, jac, hess = derivatives(view.mean, flat0, 2)
        b, fisher = first_order_gaussian(jac, hess, view.weight)
    prior_shift = jnp.linalg.solve(fisher, jax.grad(view.log_prior)(flat0))
    return b, prior_shift, fisher


def _require_gaussian(view: _View) -> None:
    if view.noise != "gaussian":
        raise ShapesValueError(
            f"second-order terms need Gaussian pixel noise (Normal or MultivariateNormal observation site); "
            f"this model's is {view.noise!r}: use noise_bias for its first-order terms"
        )


def _second_order_core(view: _View, flat0, method: str):
    del method
    _require_gaussian(view)

    def scalar(f):
        return lambda t: f(jnp.reshape(t, (1,)))

    derivs = _taylor(scalar(view.mean), flat0[0], 4)  # (5, P): mu, mu', ..., mu''''
    lp = _taylor(lambda t: jnp.atleast_1d(scalar(view.log_prior)(t)), flat0[0], 3)[1:, 0]
    return second_order_gaussian(pixel_sums(derivs, view.weight), lp)


def _mean_derivatives(mean: Callable, flat0: jax.Array, order: int = 4) -> tuple:
    """``(D1, ..., D_order)``: nested forward-mode derivatives of ``mean`` (``(P,) + (k,)*m``)."""
    return derivatives(mean, flat0, order)[1:]


def _second_mv_core(view: _View, flat0, method: str):
    del method
    _require_gaussian(view)
    derivs = _mean_derivatives(view.mean, flat0)
    lp = _mean_derivatives(view.log_prior, flat0, 3)
    return second_order_expansion(derivs, view.weight, lp, has_prior=not view.flat_prior)


_CORES = {"first": _first_order_core, "second": _second_order_core, "second_mv": _second_mv_core}
_COMPILED: dict = {}
_MAX_COMPILED = 64


def _split_kwargs(kwargs: dict):
    """Array leaves (traced) vs everything else (static, part of the compilation key)."""
    leaves, treedef = jax.tree_util.tree_flatten(kwargs)
    dynamic = tuple(i for i, v in enumerate(leaves) if isinstance(v, (jax.Array, np.ndarray)))
    static = tuple((i, v) for i, v in enumerate(leaves) if i not in dynamic)
    return [leaves[i] for i in dynamic], (treedef, dynamic, static)


def _join_kwargs(dyn, layout) -> dict:
    treedef, dynamic, static = layout
    leaves = [None] * (len(dynamic) + len(static))
    for i, v in zip(dynamic, dyn):
        leaves[i] = v
    for i, v in static:
        leaves[i] = v
    return jax.tree_util.tree_unflatten(treedef, leaves)


def _evaluate(kind: str, model, params: dict, obs_site: str, method: str, model_kwargs: dict):
    """Validate, then run the (cached, jitted) core ``kind`` at ``params``. Returns (result, names)."""
    model_kwargs = {k: v for k, v in model_kwargs.items() if k != "image"}
    params = {k: jnp.asarray(v, dtype=jnp.float64) for k, v in params.items()}
    box: dict = {}

    def probe(p):  # abstract trace: site names and validation, nothing compiled
        if _noise_kind(model, p, obs_site, model_kwargs) == "gaussian":
            _, _, _, tr = observation_site(model, p, obs_site, **model_kwargs)  # typed error if not Normal
        else:
            tr = _trace(model, p, obs_site, **model_kwargs)
        box["latent"] = tuple(_latent_names(tr, obs_site))
        box["flat_prior"] = _has_flat_prior(tr, box["latent"])
        return 0.0

    jax.eval_shape(probe, params)
    latent, flat_prior = box["latent"], box["flat_prior"]
    missing = set(latent) - set(params)
    if missing:
        raise ShapesValueError(f"params must give every latent site; missing {sorted(missing)}")
    sub = {k: params[k] for k in latent}
    flat0, unravel = ravel_pytree(sub)
    names = []
    for k in latent:
        s = jnp.shape(sub[k])
        names += [k] if s == () else [f"{k}[{i}]" for i in range(int(np.prod(s)))]
    if kind == "second" and flat0.shape[0] != 1:
        raise ShapesValueError(
            f"params: second_order_bias needs exactly one free scalar parameter (1-D, as in the paper); "
            f"got {flat0.shape[0]}: {tuple(names)} (multivariate_second_order takes any number)"
        )

    sigma = model_kwargs.pop("noise_sigma", None)
    dyn, layout = _split_kwargs(model_kwargs)
    key = (kind, method, model, obs_site, latent, tuple(jnp.shape(sub[k]) for k in latent), sigma is None, layout, flat_prior)

    def run(flat, dyn_, sigma_):
        kw = _join_kwargs(dyn_, layout)
        if sigma_ is not None:
            kw["noise_sigma"] = sigma_
        return _CORES[kind](_view(model, latent, unravel, flat, obs_site, kw, flat_prior), flat, method)

    try:
        hash(key)
    except TypeError:  # unhashable static argument: no caching, still compiled
        fn = jit(run)
    else:
        if key not in _COMPILED:
            if len(_COMPILED) >= _MAX_COMPILED:
                _COMPILED.pop(next(iter(_COMPILED)))
            _COMPILED[key] = jit(run)
        fn = _COMPILED[key]
    sigma = None if sigma is None else jnp.asarray(sigma, dtype=jnp.float64)
    return fn(flat0, dyn, sigma), tuple(names)


def first_order_gaussian(jac: jax.Array, hess: jax.Array, weight: jax.Array) -> tuple[jax.Array, jax.Array]:
    r"""Closed-form Gaussian-noise Cox–Snell bias from mean derivatives.

    Args:
        jac: ``(P, k)`` $\mu_{p,j}$.
        hess: ``(P, k, k)`` $\mu_{p,jk}$.
        weight: ``(P,)`` $1/\sigma_p^2$ (0 for masked pixels).

    Returns:
        tuple: ``(b, F)`` with $b_i = -\tfrac12 F^{-1}_{ij}\sum_p w_p\mu_{p,j}F^{-1}_{km}\mu_{p,km}$.
    """
    fisher = jnp.einsum("p,pj,pk->jk", weight, jac, jac)
    finv = spd_inv(fisher)  # k <= 2: no LAPACK call in the program (numpyro_shapes._linalg)
    trace_term = jnp.einsum("km,pkm->p", finv, hess)  # F^{-1}_{km} mu_{p,km}
    b = -0.5 * finv @ jnp.einsum("p,pj,p->j", weight, jac, trace_term)
    return b, fisher


def pixel_sums(derivs: jax.Array, weight: jax.Array) -> PixelSums:
    r"""$S_{ab} = \sum_p w_p\,\mu^{(a)}_p\mu^{(b)}_p$ from ``derivs[a] = μ^(a)`` (``(5, P)``) and ``weight = 1/σ²``."""

    def s(a, b):
        return jnp.sum(weight * derivs[a] * derivs[b])

    return PixelSums(s(0, 0), s(1, 1), s(1, 2), s(1, 3), s(2, 2), s(1, 4), s(2, 3))


def second_order_gaussian(sums: PixelSums, log_prior_derivs: jax.Array = (0.0, 0.0, 0.0)) -> SecondOrderTerms:
    r"""All one-parameter bias terms through $O(\nu^{-4})$ for Gaussian noise, from pixel sums.

    Derived by solving $L'(\hat\beta) + L_p'(\hat\beta) = 0$ order by order in the noise and
    taking Gaussian expectations (Derivations page). With $F = S_{11}$, $\ell_k = L_p^{(k)}$:

    $$
    \begin{aligned}
    b^{(1)} &= -\frac{S_{12}}{2F^2},\qquad b^{(1)}_p = \frac{\ell_1}{F},\\
    b^{(2)} &= \frac{2S_{23} - S_{14}}{8F^3} + \frac{S_{12}(4S_{13} - 3S_{22})}{4F^4} - \frac{9S_{12}^3}{8F^5},\\
    b^{(1)}[b^{(1)}] &= -\frac{S_{14} + 3S_{23}}{4F^3} + \frac{13S_{12}(S_{13} + S_{22})}{4F^4} - \frac{7S_{12}^3}{F^5},\\
    F^3 b^{(2)}_p &= \ell_1\ell_2F + \tfrac12\ell_3F - \ell_1S_{13} - \tfrac12\ell_1S_{22} + \tfrac{9\ell_1S_{12}^2}{2F} - \tfrac32\ell_1^2S_{12} - \tfrac52\ell_2S_{12},\\
    F^3 b^{(1)}[b^{(1)}]_p &= \ell_1\ell_2F + \tfrac12\ell_3F - \tfrac32\ell_1(S_{13} + S_{22}) + \tfrac{7\ell_1S_{12}^2}{F} - 2\ell_1^2S_{12} - \tfrac52\ell_2S_{12}.
    \end{aligned}
    $$

    Args:
        sums: the :class:`PixelSums`.
        log_prior_derivs: $(L_p', L_p'', L_p''')$ (zeros: flat prior, the MLE).

    Returns:
        :class:`SecondOrderTerms`.
    """
    s = sums
    f = s.s11
    l1, l2, l3 = (jnp.asarray(v, dtype=f.dtype) for v in log_prior_derivs)
    b1 = -s.s12 / (2 * f**2)
    b2 = (2 * s.s23 - s.s14) / (8 * f**3) + s.s12 * (4 * s.s13 - 3 * s.s22) / (4 * f**4) - 9 * s.s12**3 / (8 * f**5)
    bb = -(s.s14 + 3 * s.s23) / (4 * f**3) + 13 * s.s12 * (s.s13 + s.s22) / (4 * f**4) - 7 * s.s12**3 / f**5
    common = l1 * l2 * f + 0.5 * l3 * f - 2.5 * l2 * s.s12
    b2p = (common - l1 * s.s13 - 0.5 * l1 * s.s22 + 4.5 * l1 * s.s12**2 / f - 1.5 * l1**2 * s.s12) / f**3
    bbp = (common - 1.5 * l1 * (s.s13 + s.s22) + 7 * l1 * s.s12**2 / f - 2 * l1**2 * s.s12) / f**3
    return SecondOrderTerms(b1, l1 / f, b2, b2p, bb, bbp, f, s, jnp.stack([l1, l2, l3]))


def second_order_expansion(
    derivs: tuple, weight: jax.Array, log_prior_derivs: tuple, *, has_prior: bool = True
) -> MultivariateSecondOrder:
    r"""All bias terms through $O(\nu^{-4})$ for $k$ parameters and Gaussian noise, from mean derivatives.

    The intrinsic terms are the exact Gaussian expectations of the fourth-order term of the
    mode's expansion in the noise (:mod:`numpyro_shapes.expansion`):
    $b^{(2)} + b^{(2)}_p = \mathbb E\,\delta_4$, with $b^{(2)}$ its value without the prior. The
    bias-on-bias is the second-order Taylor expectation of the first-order bias function at the
    estimate, with $\mathbb E\,\delta = b + O(\nu^{-4})$ and $\mathbb E\,\delta\delta^\top = F^{-1} + O(\nu^{-4})$:

    $$
    \mathbb E\,b(\hat\theta) - b(\theta) = \partial_a b\; b_a + \tfrac12\,\partial_{ab} b\;F^{-1}_{ab} + O(\nu^{-6}),
    $$

    with $b = b^{(1)}$ (noise part) or $b^{(1)} + b^{(1)}_p$ (MAP); the derivatives of $b$ come
    from the Taylor polynomials of $\mu$ and $L_p$ about $\theta$, which are exact to the order
    needed. For $k = 1$ every term equals :func:`second_order_gaussian`'s closed form.

    Args:
        derivs: ``(D1, D2, D3, D4)``, $D_m = \partial^m\mu$ of shape ``(P,) + (k,)*m``.
        weight: ``(P,)`` $1/\sigma_p^2$ (0 for masked pixels).
        log_prior_derivs: ``(l1, l2, l3)``: gradient ``(k,)``, Hessian ``(k, k)`` and third
            derivative ``(k, k, k)`` of $L_p$ (zeros: the MLE).
        has_prior: ``False`` declares $L_p$ flat (an MLE): the noise series is then evaluated
            once instead of twice, and ``log_prior_derivs`` must be zeros.

    Returns:
        :class:`MultivariateSecondOrder`.
    """
    d1, d2, d3, d4 = derivs
    l1, l2, l3 = log_prior_derivs
    series = expected_mode_series(derivs, weight, log_prior_derivs, has_prior=has_prior)

    def first_order_at(delta):  # b^(1), b^(1) + b^(1)_p at theta + delta (Taylor polynomials)
        jac = d1 + jnp.einsum("pab,b->pa", d2, delta) + 0.5 * jnp.einsum("pabc,b,c->pa", d3, delta, delta) + jnp.einsum("pabcd,b,c,d->pa", d4, delta, delta, delta) / 6
        hess = d2 + jnp.einsum("pabc,c->pab", d3, delta) + 0.5 * jnp.einsum("pabcd,c,d->pab", d4, delta, delta)
        grad_lp = l1 + l2 @ delta + 0.5 * jnp.einsum("abc,b,c->a", l3, delta, delta)
        b, fisher = first_order_gaussian(jac, hess, weight)
        return jnp.stack([b, b + spd_solve(fisher, grad_lp)])

    zero = jnp.zeros(d1.shape[1], dtype=d1.dtype)
    b0 = first_order_at(zero)
    jac_b = jax.jacfwd(first_order_at)(zero)  # (2, k, k)
    hess_b = jax.jacfwd(jax.jacfwd(first_order_at))(zero)  # (2, k, k, k)
    bob = jnp.einsum("sia,sa->si", jac_b, b0) + 0.5 * jnp.einsum("siab,ab->si", hess_b, series.fisher_inv)
    return MultivariateSecondOrder(
        series.first_noise,
        series.first_total - series.first_noise,
        series.second_noise,
        series.second_total - series.second_noise,
        bob[0],
        bob[1] - bob[0],
        series.fisher,
    )


# --------------------------------------------------------------------------------------
# Public entry points
# --------------------------------------------------------------------------------------


def noise_bias(
    model: Callable,
    params: dict,
    *,
    obs_site: str = "image",
    method: str = "gaussian",
    model_kwargs: dict | None = None,
    **kwargs: Any,
) -> BiasTerms:
    """First-order noise bias (and prior shift) of the mode of ``model`` at ``params``.

    Args:
        model: a NumPyro model whose site ``obs_site`` is Gaussian (``Normal``, optionally
            masked / ``to_event``) — e.g. :func:`~numpyro_shapes.models.galaxy_model`.
        params: true (or estimated) values of every latent site, ``{name: value}`` for one
            galaxy.
        obs_site: name of the observation site.
        method: ``"gaussian"`` (closed form from the mean) or ``"loglik"`` (Cox–Snell tensors
            from the model's log likelihood); they agree to rounding.
        model_kwargs: the model's keyword arguments as a dict, kept apart from this function's
            options (a model keyword named ``method`` or ``obs_site`` goes here).
        **kwargs: the model's keyword arguments (``noise_sigma=``, ``flux=``, ``prior=``...;
            ``image`` is ignored). Array arguments and ``noise_sigma`` are traced; the others
            are compiled in (a compiled evaluator is cached per model and argument values).

    Returns:
        :class:`BiasTerms` in the flattened order of ``sorted(params)``.
    """
    require_x64("noise_bias")
    if method not in ("gaussian", "loglik"):
        raise ShapesValueError(f"method must be 'gaussian' or 'loglik', got {method!r}")
    (b, prior_shift, fisher), names = _evaluate("first", model, params, obs_site, method, _model_kwargs(model_kwargs, kwargs))
    return BiasTerms(b, prior_shift, fisher, ParamNames(names))


def second_order_bias(model: Callable, params: dict, *, obs_site: str = "image", model_kwargs: dict | None = None,
                      **kwargs: Any) -> SecondOrderTerms:
    r"""First- and second-order bias terms of the mode of a one-parameter ``model`` at ``params``.

    The observation site's mean is differentiated to 4th order (Taylor mode, float64) and the
    log prior to 3rd; the terms follow from :func:`second_order_gaussian`. Generic: any
    NumPyro model whose observation site is Gaussian and which has a single free scalar
    latent site (e.g. ``galaxy_model(free="e1", ...)``).

    Args:
        model: the NumPyro model.
        params: ``{name: value}`` for its single latent site.
        obs_site: name of the observation site.
        model_kwargs: the model's keyword arguments as a dict (as in :func:`noise_bias`).
        **kwargs: more of them, merged.

    Returns:
        :class:`SecondOrderTerms`.

    Raises:
        ShapesValueError: the model has more than one free parameter (``params``), or a
            latent site is missing.
        ShapesPrecisionError: x64 is off.
    """
    require_x64("second_order_bias")
    terms, _ = _evaluate("second", model, params, obs_site, "gaussian", _model_kwargs(model_kwargs, kwargs))
    return terms


def multivariate_second_order(model: Callable, params: dict, *, obs_site: str = "image", model_kwargs: dict | None = None,
                              **kwargs: Any) -> MultivariateSecondOrder:
    r"""Bias terms of the mode through $O(\nu^{-4})$ for a model with any number of free parameters.

    Beyond the paper (whose second order is one-dimensional): the intrinsic second-order bias
    and the bias-on-bias for every free parameter jointly (e.g. $e_1, e_2$, or $e$ with size,
    flux and centroid), from the mode's expansion in the noise solved order by order and its
    exact Gaussian expectation (:func:`second_order_expansion`). The mean is differentiated
    to 4th order by nested forward mode (float64), the log prior to 3rd.

    Cost: the expectation takes $D^2 + D + 1$ evaluations of the series, with
    $D = \min(P, k + k(k+1)/2)$ (the span of the first and second derivatives:
    :mod:`numpyro_shapes.expansion`): $D = 5$ for two parameters, 27 for six. For six the
    fourth derivatives of the mean cost more than the expectation. A flat prior (an MLE) is
    detected and its series evaluated once.

    Args:
        model: a NumPyro model with a Gaussian observation site ``obs_site``.
        params: ``{name: value}`` for every latent site (one galaxy).
        obs_site: name of the observation site.
        model_kwargs: the model's keyword arguments as a dict (as in :func:`noise_bias`).
        **kwargs: more of them, merged.

    Returns:
        :class:`MultivariateSecondOrder` in the flattened order of ``sorted(params)``.

    Raises:
        ShapesValueError: a latent site is missing.
        ShapesPrecisionError: x64 is off.
    """
    require_x64("multivariate_second_order")
    terms, _ = _evaluate("second_mv", model, params, obs_site, "gaussian", _model_kwargs(model_kwargs, kwargs))
    return terms


class ConvergenceSNR(NamedTuple):
    r"""S/N below which the perturbative series stops converging (paper figs. 4 and 8).

    Attributes:
        equal: $\nu_\mathrm{min}$, where $|b^{(2)}| = |b^{(1)}|$.
        ten_percent: where $|b^{(2)}| = 0.1\,|b^{(1)}|$ ($= \sqrt{10}\,\nu_\mathrm{min}$).
    """

    equal: jax.Array
    ten_percent: jax.Array


def nu_min(terms: SecondOrderTerms, snr: jax.Array | None = None) -> ConvergenceSNR:
    r"""$\nu_\mathrm{min}$: the S/N at which the intrinsic second-order bias equals the first-order one.

    Since $b^{(1)} = c_1\nu^{-2}$ and $b^{(2)} = c_2\nu^{-4}$ at a fixed galaxy (prior parts
    included: they scale the same way), $|b^{(2)}| = f\,|b^{(1)}|$ at
    $\nu^2 = |c_2/c_1|/f$, i.e.

    $$
    \nu_\mathrm{min} = \nu\,\sqrt{\left|\frac{b^{(2)} + b^{(2)}_p}{b^{(1)} + b^{(1)}_p}\right|},
    \qquad \nu_{10\%} = \sqrt{10}\,\nu_\mathrm{min},
    $$

    where $\nu$ is the S/N at which ``terms`` were evaluated; the result does not depend on
    that noise level.

    Args:
        terms: from :func:`second_order_bias` at some ``noise_sigma``.
        snr: the S/N belonging to that ``noise_sigma`` in the convention wanted, e.g.
            ``numpyro_shapes.sims.snr_for_noise_sigma(noise_sigma)`` for the paper's
            (reference galaxy at $e = (0.3, 0)$). Default: the model's own S/N at the given
            parameters, $\sqrt{S_{00}} = \sqrt{\sum_p \mu_p^2/\sigma_p^2}$.

    Returns:
        :class:`ConvergenceSNR`.
    """
    if snr is None:
        snr = jnp.sqrt(terms.sums.s00)
    else:
        check_positive("snr", snr)
    nu = jnp.asarray(snr, dtype=jnp.float64) * jnp.sqrt(jnp.abs(terms.second_total / terms.first_total))
    return ConvergenceSNR(nu, jnp.sqrt(10.0) * nu)


class Corrected(NamedTuple):
    """Bias-corrected estimates of a :class:`~numpyro_shapes.fit.MapFit`.

    Attributes:
        estimate: ``(n, k)`` $\\hat\\beta^{(1)} = \\hat\\beta - b^{(1)}(\\hat\\beta) - F^{-1}\\nabla L_p(\\hat\\beta)$
            (order 1) or $\\hat\\beta^{(2)}$ (order 2); NaN for galaxies whose fit did not
            converge (they must not enter any average).
        raw: ``(n, k)`` the uncorrected modes.
        noise: ``(n, k)`` the noise-bias term $b^{(1)}$ used.
        prior: ``(n, k)`` the prior term used (0 for the MLE).
        valid: ``(n,)`` True where the fit converged (and the correction is finite).
        names: flattened parameter names.
        second: order 2 only: the ``(n,)``-batched terms at the estimates,
            :class:`SecondOrderTerms` (one free parameter) or :class:`MultivariateSecondOrder`
            (several); ``None`` for order 1.
        cov: ``(n, k, k)`` the estimate's covariance to leading order, $F^{-1}$ at the mode
            (the inverse of the likelihood's Fisher information, :attr:`MapFit.fisher`; NaN
            where not valid). The corrected MAP is the MLE to first order (its prior term
            $F^{-1}\\nabla L_p$ is removed), so its sampling covariance is the Cramér–Rao bound,
            not the posterior's $H^{-1}$; the correction itself changes it at relative
            $O(\\nu^{-2})$ (``docs/derivations.md``).
    """

    estimate: jax.Array
    raw: jax.Array
    noise: jax.Array
    prior: jax.Array
    valid: jax.Array
    names: tuple
    second: SecondOrderTerms | None = None
    cov: jax.Array | None = None


def _check_order(order: int) -> None:
    if order not in (1, 2):
        raise ShapesValueError(f"order must be 1 or 2, got {order!r}")


def _terms_of_order(order: int, model, params, obs_site: str = "image", /, **kwargs):
    """Array-only terms (vmappable): :class:`BiasTerms` without names, :class:`SecondOrderTerms`
    (one free parameter: the closed form) or :class:`MultivariateSecondOrder` (several).
    ``kwargs`` are the model's own, all of them (none is taken as an option of
    :func:`noise_bias`: a model keyword named ``method`` or ``obs_site`` reaches the model)."""
    if order == 1:
        (b, prior_shift, fisher), _ = _evaluate("first", model, params, obs_site, "gaussian", kwargs)
        return BiasTerms(b, prior_shift, fisher, ParamNames())
    kind = "second" if sum(int(np.prod(jnp.shape(v))) for v in params.values()) == 1 else "second_mv"
    return _evaluate(kind, model, params, obs_site, "gaussian", kwargs)[0]


_TERM_RUNNERS: dict = {}
_MAX_TERM_RUNNERS = 32


def _terms_runner(spec, order: int, opt_level: int | None = None):
    """A jitted, vmapped bias-term evaluator for ``spec``'s model, cached like the fit runners
    (on the model and the values of its arguments), so repeated ``correct`` calls on catalogues
    of the same model reuse one compilation. Per-galaxy arguments
    (:func:`~numpyro_shapes.fit.per_galaxy.per_galaxy`) are row arguments after ``sigma``:
    ``run(flat, sigma, *per_rows)``, each row's terms with its own values. ``opt_level``: XLA's
    optimisation level of the program (``numpyro_shapes._xla.opt_level_for`` the call's row
    count; ``None``: XLA's default)."""
    shared, _ = split_per_galaxy(spec.model_kwargs)
    _, per_tree = per_galaxy_leaves(spec.model_kwargs)
    traced, static = _split_distributions(shared)
    key = (_Ref(spec.model), _freeze(static), tuple(sorted(traced)), spec.names, spec.shapes, int(order), str(per_tree), spec.stamp)
    if opt_level is not None:
        key = key + (("opt_level", int(opt_level)),)
    if key not in _TERM_RUNNERS:
        template = {n: jnp.zeros(s) for n, s in zip(spec.names, spec.shapes)}
        _, unravel = ravel_pytree(template)

        def terms(flat, sigma, dists, *per_rows):
            per = jax.tree_util.tree_unflatten(per_tree, per_rows) if per_rows else {}
            return _terms_of_order(order, spec.model, unravel(flat), noise_sigma=_noise_map(sigma, spec.stamp), **static, **dists, **per)

        def batched(flat, sigma, dists, *per_rows):
            return jax.vmap(terms, in_axes=(0, 0, None) + (0,) * len(per_rows))(flat, sigma, dists, *per_rows)

        fn = jit(batched, store_key=_stable_key(("bias_terms",) + key), opt_level=opt_level)
        if len(_TERM_RUNNERS) >= _MAX_TERM_RUNNERS:
            _TERM_RUNNERS.pop(next(iter(_TERM_RUNNERS)))
        _TERM_RUNNERS[key] = (spec.model, fn)  # holding the model keeps its id unique
    fn = _TERM_RUNNERS[key][1]
    return lambda flat, sigma, *per_rows: fn(flat, sigma, traced, *per_rows)


#: Working-set budget (array elements, pixels included) of one chunk of multivariate
#: second-order terms: 128 rows for the paper's 2-free 10 x 10 stamps (``docs/performance.md``).
_EXPANSION_BUDGET = 6_400_000

#: Fewest rows in a chunk of second-order terms (below it the per-call overhead dominates).
_EXPANSION_MIN_CHUNK = 16


def _expansion_batch(k: int, n_pix: int, batch_size: int) -> int:
    r"""Chunk length for order-2 terms of ``k`` parameters on ``n_pix``-pixel stamps: the
    expectation evaluates the series at up to $D^2 + D + 1$ points ($D \le k + k(k+1)/2$
    distinct multi-indices), each with $k^4 N_\mathrm{pix}$-element derivative arrays, so a
    chunk holds about $(D^2 + D + 1)\,k^4 N_\mathrm{pix}$ elements per row; the largest power of
    two within :data:`_EXPANSION_BUDGET`, at least :data:`_EXPANSION_MIN_CHUNK`. A chunk larger
    than the cache costs more per row, not less (4096 rows of 2-free terms were twice as slow per
    row as 128), and the per-row cost stays constant however many rows there are."""
    if k == 1:
        return batch_size
    d = n_distinct_multi_indices(k, SPAN_ORDER)
    rows = _EXPANSION_BUDGET // max((d * d + d + 1) * k**4 * max(int(n_pix), 1), 1)
    rows = 1 << max(int(rows), 1).bit_length() - 1
    return int(max(1, min(batch_size, max(_EXPANSION_MIN_CHUNK, rows))))


def _batched_terms(spec, flat: jax.Array, sigma: jax.Array, order: int, batch_size: int = 4096, rows: np.ndarray | None = None):
    """Bias terms of ``spec``'s model at each row of ``flat`` (noise ``sigma`` per row), in
    chunks. ``rows``: the fitted galaxies the rows are (their per-galaxy arguments; ``None``:
    every galaxy, in order)."""
    flat = jnp.asarray(flat)
    if order == 2:
        batch_size = _expansion_batch(flat.shape[-1], _stamp_pixels(spec, sigma), batch_size)
    kwargs = spec.model_kwargs if rows is None else take_kwargs(spec.model_kwargs, rows)
    check_per_galaxy(kwargs, flat.shape[0])
    per_rows, _ = per_galaxy_leaves(kwargs)
    return map_chunks(_terms_runner(spec, order, opt_level_for(flat.shape[0])), (flat, jnp.asarray(sigma), *per_rows), batch_size)


def _noise_map(sigma: jax.Array, stamp: tuple[int, int] | None) -> jax.Array:
    """One galaxy's noise as the model sees it in the bias terms: a scalar ``sigma`` broadcast
    to the fitted stamp shape (``stamp``), so that a model evaluated without its image (the
    terms integrate over the data) renders the stamp it was fitted on, not a default one."""
    if stamp is None or jnp.ndim(sigma) >= 2:
        return sigma
    return jnp.broadcast_to(sigma, tuple(stamp))


def _stamp_pixels(spec, sigma) -> int:
    """Elements of the model's observation site (``image``), from an abstract trace with the
    first row's noise: shapes only, nothing computed or compiled."""
    template = {n: jnp.zeros(s) for n, s in zip(spec.names, spec.shapes)}
    sigma0 = jax.ShapeDtypeStruct(np.shape(sigma)[1:], jnp.result_type(float))

    def obs_shape(p, sig):
        tr = _trace(spec.model, p, "image", noise_sigma=_noise_map(sig, spec.stamp), **row_kwargs(spec.model_kwargs, 0))
        return tr["image"]["value"] if "image" in tr else jnp.zeros(())

    return max(1, int(np.prod(jax.eval_shape(obs_shape, template, sigma0).shape)))


def correct(fit: MapFit, order: int = 1) -> Corrected:
    r"""The paper's post-processing transform, per galaxy, with the terms at the estimate.

    * order 1: $\hat\beta^{(1)} = \hat\beta - b^{(1)}(\hat\beta)$ (prior term included for a MAP);
    * order 2 (any number of free parameters): $\hat\beta^{(2)} = \hat\beta - b^{(1)}(\hat\beta) - b^{(2)}(\hat\beta) + b^{(1)}[b^{(1)}](\hat\beta)$,
      each term with its prior part for a MAP. Its bias is $O(\nu^{-6})$.

    The bias terms are evaluated at the estimate itself (the MLE/MAP as a proxy for the truth),
    from the same model and arguments that were fitted, batched with ``vmap``.

    Args:
        fit: a :class:`~numpyro_shapes.fit.MapFit`.
        order: 1 or 2.

    Returns:
        :class:`Corrected`.

    Raises:
        ShapesValueError: ``order`` not 1 or 2.
        ShapesPrecisionError: x64 is off.
    """
    require_x64("correct")
    _check_order(order)
    terms = _batched_terms(fit.spec, fit.flat, fit.noise_sigma, order)
    if order == 1:
        b, p, second = terms.first_order, terms.prior, None
        est = fit.flat - b - p
    else:
        b, p, second = terms.first_order.reshape(fit.flat.shape), terms.prior.reshape(fit.flat.shape), terms
        est = fit.flat - terms.correction.reshape(fit.flat.shape)
    return _corrected(fit, est, b, p, second)


def _corrected(fit: MapFit, est: jax.Array, b: jax.Array, p: jax.Array, second=None) -> Corrected:
    """:class:`Corrected` with the estimates of non-converged (or non-finite) fits set to NaN."""
    valid = fit.converged & jnp.all(jnp.isfinite(est), axis=-1)
    est = jnp.where(valid[:, None], est, jnp.nan)
    cov = None
    if fit.fisher is not None:
        fisher = np.asarray(fit.fisher)
        ok = np.asarray(valid) & np.all(np.isfinite(fisher), axis=(1, 2))
        inv = np.full(fisher.shape, np.nan)
        try:
            inv[ok] = np.linalg.inv(fisher[ok])
        except np.linalg.LinAlgError:  # some information singular: those rows get no covariance
            for i in np.flatnonzero(ok):
                try:
                    inv[i] = np.linalg.inv(fisher[i])
                except np.linalg.LinAlgError:
                    pass
        cov = jnp.asarray(inv)
    return Corrected(est, fit.flat, b, p, valid, ParamNames(fit.spec.flat_names), second, cov)


def _first_order_at_mode(theta_flat, jac, hess, weight, log_prior):
    """The order-1 terms of :func:`correct` from the fit's own mean derivatives at the mode."""
    b, fisher = first_order_gaussian(jac, hess, weight)
    return b, spd_solve(fisher, jax.grad(log_prior)(theta_flat))


def fit_and_correct(model: Callable, images: jax.Array, *, noise_sigma: jax.Array | None = None, **kwargs: Any) -> tuple[MapFit, Corrected]:
    r"""``fit = fit_map(...)`` and ``correct(fit, order=1)`` in one pass over the catalogue.

    Same arguments and same results as the two calls (to rounding: the terms are computed in
    another compiled program). With ``method="fast"`` the first-order terms
    $b^{(1)} = -\tfrac12 F^{-1}\sum_p w_p\,\partial\mu_p\,\mathrm{tr}(F^{-1}\partial^2\mu_p)$ and
    $F^{-1}\nabla L_p$ are built from the derivatives $\partial\mu_p$, $\partial^2\mu_p$ that
    the fit's final diagnosis has already computed at the mode (:func:`first_order_gaussian`),
    so the correction costs a few small contractions per galaxy instead of a second pass through
    the renderer; rows refitted by the robust fallback, and every row of the robust path
    (``method="robust"``, or ``"auto"`` for a model the fast path cannot take), get their terms
    from :func:`correct`'s evaluator.

    Args:
        model: as :func:`~numpyro_shapes.fit.fit_map`.
        images: as :func:`~numpyro_shapes.fit.fit_map`.
        noise_sigma: as :func:`~numpyro_shapes.fit.fit_map`.
        **kwargs: :func:`~numpyro_shapes.fit.fit_map`'s options (``mask=``, ``weight=``,
            ``model_kwargs=``, ``data_arg=``, ``noise_arg=``, ``obs_site=``, ...) and the
            model's fixed arguments.

    Returns:
        tuple: ``(MapFit, Corrected)``.

    Raises:
        as :func:`~numpyro_shapes.fit.fit_map` and :func:`correct`.
    """
    require_x64("fit_and_correct")
    fit, extra, fast_rows = _fit_with(_first_order_at_mode, model, images, noise_sigma=noise_sigma, **kwargs)
    if extra is None:  # the robust path fitted every row
        return fit, correct(fit, order=1)
    b, p = extra
    b, p = np.array(b), np.array(p)
    redo = np.flatnonzero(~fast_rows)
    if redo.size:
        terms = _batched_terms(fit.spec, fit.flat[redo], fit.noise_sigma[redo], 1, rows=redo)
        b[redo], p[redo] = np.asarray(terms.first_order), np.asarray(terms.prior)
    b, p = jnp.asarray(b), jnp.asarray(p)
    return fit, _corrected(fit, fit.flat - b - p, b, p)


class GlobalBias(NamedTuple):
    r"""Population-averaged bias $\langle b\rangle_S$ (paper eq. ggl).

    Attributes:
        mean: ``(k,)`` weighted mean of ``per_sample``.
        per_sample: ``(n, k)`` the bias at each sample point: $b^{(1)} + b^{(1)}_p$ (order 1)
            or $b^{(1)} + b^{(1)}_p + b^{(2)} + b^{(2)}_p$ (order 2; no bias-on-bias: the
            points are true parameters).
        weights: ``(n,)`` normalised weights used.
    """

    mean: jax.Array
    per_sample: jax.Array
    weights: jax.Array


def _bias_of_order(terms, order: int) -> jax.Array:
    if order == 1:
        return terms.total
    out = terms.first_total + terms.second_total
    return out[..., None] if isinstance(terms, SecondOrderTerms) else out


def _average(per_sample: jax.Array, weights: jax.Array | None) -> GlobalBias:
    n = per_sample.shape[0]
    w = jnp.ones(n) if weights is None else jnp.asarray(weights, dtype=jnp.float64)
    if w.shape != (n,):
        raise ShapesValueError(f"weights must have shape ({n},) (one per sample), got {w.shape}")
    if not bool(jnp.all(w >= 0)) or not float(jnp.sum(w)) > 0:
        raise ShapesValueError("weights must be >= 0 with a positive sum")
    w = w / jnp.sum(w)
    return GlobalBias(jnp.sum(w[:, None] * per_sample, axis=0), per_sample, w)


def global_bias(
    model: Callable,
    params: dict,
    *,
    order: int = 1,
    weights: jax.Array | None = None,
    obs_site: str = "image",
    **model_kwargs: Any,
) -> GlobalBias:
    r"""$\langle b(\beta_s)\rangle_S$: the bias averaged over a sample of true parameters.

    The global correction of the paper's sections 5–6 subtracts this from the average of the
    uncorrected estimates, $\langle\hat\beta\rangle_S - \langle b(\beta_s)\rangle_S$: its
    residual is the source-averaged intrinsic second-order bias at order 1 (no bias-on-bias
    term, because the bias is evaluated at the truth), and $O(\nu^{-6})$ at order 2.

    Args:
        model: the NumPyro model.
        params: a batch of true parameters ``{name: (n, *site_shape)}``.
        order: 1 or 2 (any number of parameters; order 2 uses the closed form for one free
            parameter and :func:`multivariate_second_order` for several).
        weights: optional ``(n,)`` non-negative weights (e.g. prior weights on a grid).
        obs_site: name of the observation site.
        **model_kwargs: the model's arguments (a single ``noise_sigma`` for the sample).

    Returns:
        :class:`GlobalBias`.
    """
    require_x64("global_bias")
    params = {k: jnp.asarray(v, dtype=jnp.float64) for k, v in params.items()}
    sizes = {int(jnp.shape(v)[0]) if jnp.ndim(v) else None for v in params.values()}
    if len(sizes) != 1 or None in sizes:
        raise ShapesValueError(f"params must be a batch with one leading length for every site, got shapes {[jnp.shape(v) for v in params.values()]}")
    if order not in (1, 2):
        raise ShapesValueError(f"order must be 1 or 2, got {order!r}")
    terms = jit(jax.vmap(lambda p: _terms_of_order(order, model, p, obs_site, **model_kwargs)))(params)
    return _average(_bias_of_order(terms, order), weights)


class GlobalCorrected(NamedTuple):
    r"""Globally corrected population mean $\langle\hat\beta\rangle_S - \langle b\rangle_S$.

    Attributes:
        estimate: ``(k,)`` the corrected mean.
        raw_mean: ``(k,)`` mean of the valid uncorrected estimates.
        raw_stderr: ``(k,)`` its standard error (sample standard deviation / $\sqrt{n}$).
        bias: the :class:`GlobalBias` subtracted.
        n_valid: number of converged fits averaged.
    """

    estimate: jax.Array
    raw_mean: jax.Array
    raw_stderr: jax.Array
    bias: GlobalBias
    n_valid: jax.Array


def correct_global(fit: MapFit, truth: jax.Array | None = None, *, order: int = 1, weights: jax.Array | None = None) -> GlobalCorrected:
    r"""Global correction of a batch of fits: $\langle\hat\beta\rangle_S - \langle b(\beta_s)\rangle_S$.

    Args:
        fit: a :class:`~numpyro_shapes.fit.MapFit` of the population (converged fits enter
            the mean; the others are left out).
        truth: ``(m, k)`` flattened true parameters of the source population (the paper's
            known intrinsic distribution), evaluated with the fit's model and noise
            (``m == n``: paired with each galaxy's noise; else the fit's noise must be one
            value). ``None``: the bias is averaged over the valid estimates themselves, which
            brings back the bias-on-bias term at second order.
        order: 1 or 2.
        weights: optional ``(m,)`` weights of the truth sample.

    Returns:
        :class:`GlobalCorrected`.
    """
    require_x64("correct_global")
    _check_order(order)
    valid = np.asarray(fit.converged)
    if not valid.any():
        raise ShapesValueError("fit has no converged galaxy to average")
    raw = fit.flat[valid]
    sig = fit.noise_sigma
    rows = None
    if truth is None:
        sample, sample_sigma, rows = raw, sig[valid], np.flatnonzero(valid)
    else:
        sample = jnp.atleast_2d(jnp.asarray(truth, dtype=jnp.float64))
        if sample.shape[-1] != fit.flat.shape[-1]:
            raise ShapesValueError(f"truth must be (m, {fit.flat.shape[-1]}) flattened parameters, got shape {sample.shape}")
        if sample.shape[0] == fit.flat.shape[0]:
            sample_sigma = sig
        elif split_per_galaxy(fit.spec.model_kwargs)[1]:
            raise ShapesValueError("truth: with per-galaxy model arguments (per_galaxy) give one truth row per fitted galaxy")
        elif bool(jnp.all(sig == sig[:1])):
            sample_sigma = jnp.broadcast_to(sig[:1], (sample.shape[0],) + sig.shape[1:])
        else:
            raise ShapesValueError("truth: with per-galaxy noise levels give one truth row per fitted galaxy")
    terms = _batched_terms(fit.spec, sample, sample_sigma, order, rows=rows)
    gb = _average(_bias_of_order(terms, order), weights)
    n = raw.shape[0]
    mean = jnp.mean(raw, axis=0)
    stderr = jnp.std(raw, axis=0, ddof=1) / jnp.sqrt(n) if n > 1 else jnp.full_like(mean, jnp.nan)
    return GlobalCorrected(mean - gb.mean, mean, stderr, gb, jnp.asarray(n))


# --------------------------------------------------------------------------------------
# Continuum limit
# --------------------------------------------------------------------------------------


def continuum_galaxy_model(
    image: jax.Array | None = None,
    *,
    noise_sigma: jax.Array,
    flux: jax.Array,
    free: str = "e1",
    e_fixed: jax.Array = (0.0, 0.0),
    size: float = 1.2,
    prior: dist.Distribution | None = None,
    psf_sigma: float | None = None,
    pixel_scale: float = 1.0,
    order: int = 16,
) -> None:
    r"""The galaxy model in the continuum (zero pixel size) limit, for the bias engine.

    Same latent ellipticity site (and default flat priors) as
    :func:`~numpyro_shapes.models.galaxy_model`, but the observation site ``image`` is the
    vector of pseudo-pixels of :func:`~numpyro_shapes.render.gaussian_continuum`, whose sums
    of derivative products are the continuum integrals,
    $\sum_k \partial^a\mu_k\partial^b\mu_k = a^2\!\int \partial^a I\,\partial^b I\,d^2x$. Every
    pixel sum $S_{ab}$ — hence every bias term of :func:`noise_bias` and
    :func:`second_order_bias` — is then its continuum limit at the same ``noise_sigma`` per
    pixel of size ``pixel_scale`` (paper figs. 1–3, 5–6). Use it for bias terms only: it is
    not an image (``order**2`` nodes, in no spatial order).

    Args:
        image: ignored by the bias engine (``None`` simulates).
        noise_sigma: noise per pixel of size ``pixel_scale``.
        flux: total flux $S_T$ (held fixed as $e$ varies).
        free: ``"e"``, ``"e1"`` or ``"e2"`` (the other component from ``e_fixed``).
        e_fixed: ``(e1, e2)`` for the fixed component.
        size: scale length $r$.
        prior: prior of the free site (default flat: MLE).
        psf_sigma: Gaussian PSF width or ``None``.
        pixel_scale: pixel size the noise refers to.
        order: Gauss–Hermite nodes per axis (>= 9 for 4th derivatives).
    """
    if free not in FREE_CHOICES:
        raise ShapesValueError(f"free must be one of {FREE_CHOICES}, got {free!r}")
    check_integer("order", order, minimum=9, note="Gauss-Hermite nodes per axis, exact for 4th derivatives")
    check_positive("noise_sigma", noise_sigma)
    check_positive("size", size)
    if free == "e":
        e = numpyro.sample("e", UniformDisk() if prior is None else prior)
    else:
        value = numpyro.sample(free, dist.Uniform(-1.0, 1.0) if prior is None else prior)
        fixed = jnp.asarray(e_fixed, dtype=jnp.result_type(value, float))
        e = jnp.stack([value, fixed[1]] if free == "e1" else [fixed[0], value])
    mean = gaussian_continuum(e, size, flux, psf_sigma=psf_sigma, pixel_scale=pixel_scale, order=order)
    numpyro.sample("image", dist.Normal(mean, noise_sigma).to_event(1), obs=image)
