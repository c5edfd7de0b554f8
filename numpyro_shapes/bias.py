r"""Analytic noise bias of the MLE/MAP, read off the model itself (first-order slice).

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
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpyro.distributions as dist
from jax.flatten_util import ravel_pytree
from numpyro import handlers

from .errors import ShapesValueError, require_x64
from .fit import MapFit

__all__ = ["BiasTerms", "Corrected", "noise_bias", "correct", "observation_site", "first_order_gaussian"]


class BiasTerms(NamedTuple):
    """First-order bias terms at given parameters (flattened parameter order).

    Attributes:
        first_order: ``(k,)`` Cox–Snell noise bias of the MLE, $b^{(1)}$.
        prior: ``(k,)`` prior-induced shift of the MAP, $F^{-1}\\nabla L_p$ (zero for a flat prior).
        fisher: ``(k, k)`` Fisher information $F$.
        names: flattened parameter names.
    """

    first_order: jax.Array
    prior: jax.Array
    fisher: jax.Array
    names: tuple

    @property
    def total(self) -> jax.Array:
        """$b^{(1)} + F^{-1}\\nabla L_p$: the first-order bias of the MAP."""
        return self.first_order + self.prior


def _unwrap_normal(fn):
    """(Normal, mask) under Independent/Masked wrappers, or raise."""
    mask = None
    while True:
        if isinstance(fn, dist.Independent):
            fn = fn.base_dist
        elif isinstance(fn, dist.MaskedDistribution):
            m = fn._mask
            mask = m if mask is None else (mask & m)
            fn = fn.base_dist
        elif isinstance(fn, dist.Normal):
            return fn, mask
        else:
            raise ShapesValueError(f"the observation site must be a Normal (optionally masked / to_event); got {type(fn).__name__}")


def observation_site(model: Callable, params: dict, obs_site: str = "image", **model_kwargs: Any) -> tuple:
    """Mean, sigma and mask of the Gaussian observation site at ``params`` (from a trace).

    Returns:
        tuple: ``(loc, scale, weight, trace)`` -- the site's mean and standard deviation
        (broadcast to the site's shape), 1/0 mask weights, and the full trace.
    """
    tr = handlers.trace(handlers.seed(handlers.substitute(model, data=params), jax.random.PRNGKey(0))).get_trace(**model_kwargs)
    if obs_site not in tr:
        raise ShapesValueError(f"model has no site {obs_site!r}; sites: {sorted(tr)}")
    normal, mask = _unwrap_normal(tr[obs_site]["fn"])
    loc = normal.loc
    scale = jnp.broadcast_to(normal.scale, jnp.shape(loc))
    w = jnp.ones(jnp.shape(loc)) if mask is None else jnp.broadcast_to(jnp.asarray(mask, float), jnp.shape(loc))
    return loc, scale, w, tr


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
    finv = jnp.linalg.inv(fisher)
    trace_term = jnp.einsum("km,pkm->p", finv, hess)  # F^{-1}_{km} mu_{p,km}
    b = -0.5 * finv @ jnp.einsum("p,pj,p->j", weight, jac, trace_term)
    return b, fisher


def _latent_names(tr, obs_site):
    return sorted(k for k, s in tr.items() if s["type"] == "sample" and not s["is_observed"] and k != obs_site)


def noise_bias(
    model: Callable,
    params: dict,
    *,
    obs_site: str = "image",
    method: str = "gaussian",
    **model_kwargs: Any,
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
        **model_kwargs: the model's keyword arguments (``noise_sigma=``, ``flux=``, ``prior=``...;
            ``image`` is ignored).

    Returns:
        :class:`BiasTerms` in the flattened order of ``sorted(params)``.
    """
    require_x64("noise_bias")
    if method not in ("gaussian", "loglik"):
        raise ShapesValueError(f"method must be 'gaussian' or 'loglik', got {method!r}")
    model_kwargs = {k: v for k, v in model_kwargs.items() if k != "image"}
    params = {k: jnp.asarray(v, dtype=jnp.float64) for k, v in params.items()}
    _, scale, w, tr = observation_site(model, params, obs_site, **model_kwargs)
    latent = _latent_names(tr, obs_site)
    missing = set(latent) - set(params)
    if missing:
        raise ShapesValueError(f"params must give every latent site; missing {sorted(missing)}")
    flat0, unravel = ravel_pytree({k: params[k] for k in latent})

    def mean_flat(tf):
        return observation_site(model, unravel(tf), obs_site, **model_kwargs)[0].ravel()

    weight = (w / scale**2).ravel()

    def log_prior(tf):
        t = handlers.trace(handlers.seed(handlers.substitute(model, data=unravel(tf)), jax.random.PRNGKey(0))).get_trace(**model_kwargs)
        return sum(jnp.sum(t[k]["fn"].log_prob(t[k]["value"])) for k in latent)

    if method == "gaussian":
        jac = jax.jacfwd(mean_flat)(flat0)
        hess = jax.jacfwd(jax.jacfwd(mean_flat))(flat0)
        b, fisher = first_order_gaussian(jac, hess, weight)
    else:
        mu0 = mean_flat(flat0)
        sig2 = jnp.where(weight > 0, 1.0 / jnp.where(weight > 0, weight, 1.0), 0.0)

        def loglik(tf, d):
            return -0.5 * jnp.sum(weight * (d - mean_flat(tf)) ** 2)

        fisher = -jax.hessian(loglik)(flat0, mu0)
        k3 = jax.jacfwd(jax.jacfwd(jax.jacfwd(loglik)))(flat0, mu0)  # E d3L = d3L at d = mu
        dk = jax.jacfwd(jax.grad(loglik, argnums=0), argnums=1)(flat0, mu0)  # (k, P)
        djm = jax.jacfwd(jax.hessian(loglik, argnums=0), argnums=1)(flat0, mu0)  # (k, k, P)
        jkjm = jnp.einsum("p,kp,jmp->kjm", sig2, dk, djm)  # J_{k,jm}
        finv = jnp.linalg.inv(fisher)
        b = 0.5 * jnp.einsum("ij,km,jkm->i", finv, finv, k3 + 2.0 * jnp.transpose(jkjm, (1, 0, 2)))
    prior_shift = jnp.linalg.solve(fisher, jax.grad(log_prior)(flat0))
    names = []
    for k in latent:
        s = jnp.shape(params[k])
        names += [k] if s == () else [f"{k}[{i}]" for i in range(int(jnp.size(params[k])))]
    return BiasTerms(b, prior_shift, fisher, tuple(names))


class Corrected(NamedTuple):
    """First-order bias-corrected estimates of a :class:`~numpyro_shapes.fit.MapFit`.

    Attributes:
        estimate: ``(n, k)`` $\\hat\\beta^{(1)} = \\hat\\beta - b^{(1)}(\\hat\\beta) - F^{-1}\\nabla L_p(\\hat\\beta)$;
            NaN for galaxies whose fit did not converge (they must not enter any average).
        raw: ``(n, k)`` the uncorrected modes.
        noise: ``(n, k)`` the noise-bias term $b^{(1)}$ used.
        prior: ``(n, k)`` the prior term used (0 for the MLE).
        valid: ``(n,)`` True where the fit converged (and the correction is finite).
        names: flattened parameter names.
    """

    estimate: jax.Array
    raw: jax.Array
    noise: jax.Array
    prior: jax.Array
    valid: jax.Array
    names: tuple


def correct(fit: MapFit, order: int = 1) -> Corrected:
    r"""The paper's post-processing transform, per galaxy: $\hat\beta^{(1)} = \hat\beta - b^{(1)}(\hat\beta)$.

    The bias terms are evaluated at the estimate itself (the MLE/MAP as a proxy for the truth),
    from the same model and arguments that were fitted, batched with ``vmap``.

    Args:
        fit: a :class:`~numpyro_shapes.fit.MapFit`.
        order: 1 (first order). Second order is not implemented yet and raises.

    Returns:
        :class:`Corrected`.

    Raises:
        ShapesValueError: ``order`` other than 1.
        ShapesPrecisionError: x64 is off.
    """
    require_x64("correct")
    if order != 1:
        raise ShapesValueError(f"order must be 1 (second-order correction is not implemented yet), got {order!r}")
    spec = fit.spec
    kwargs = {k: v for k, v in spec.model_kwargs.items()}
    template = {n: jnp.zeros(s) for n, s in zip(spec.names, spec.shapes)}
    _, unravel = ravel_pytree(template)

    def one(flat, sigma):
        t = noise_bias(spec.model, unravel(flat), noise_sigma=sigma, **kwargs)
        return t.first_order, t.prior

    b, p = jax.jit(jax.vmap(one))(fit.flat, fit.noise_sigma)
    est = fit.flat - b - p
    valid = fit.converged & jnp.all(jnp.isfinite(est), axis=-1)
    est = jnp.where(valid[:, None], est, jnp.nan)
    return Corrected(est, fit.flat, b, p, valid, spec.flat_names)
