"""What a fit returns: per-galaxy status codes, the static description of what was fitted, and
the batched result (:class:`MapFit`), plus :class:`GalaxyFit`, the per-galaxy fields both fitting
paths produce."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import ShapesValueError

#: Latent site names treated as ellipticity (get extra starts and the boundary check).
ELLIPTICITY_SITES = ("e", "e1", "e2")


class FitStatus(enum.IntEnum):
    """Per-galaxy outcome of :func:`fit_map` (stored as ``int`` codes in :attr:`MapFit.status`)."""

    #: Newton decrement below tolerance at a strict local maximum.
    CONVERGED = 0
    #: Iteration limit reached before the decrement fell below tolerance.
    MAX_ITERATIONS = 1
    #: NaN/inf in the parameters, log density, gradient or Hessian (e.g. a NaN pixel).
    NON_FINITE = 2
    #: The ellipticity ran to the edge of its support, |e| -> 1 (no interior mode).
    ON_BOUNDARY = 3
    #: Stationary point whose Hessian is not negative definite (saddle or flat direction).
    NOT_A_MAXIMUM = 4
    #: ``method="fast"``: the global-mode screen found a second mode that the fit could not
    #: rank below this one (an equal log density, or a second fit from it that did not converge).
    MULTIMODAL = 5
    #: A converged mode (or a flat stationary point) about which the data say (almost) nothing: the likelihood alone cannot
    #: place the ellipticity within the unit disk (its Cramér–Rao standard deviation from the
    #: Fisher information, :attr:`MapFit.fisher`, is at least
    #: :data:`~numpyro_shapes.fit.status.LOW_INFORMATION_SIGMA`), so the mode is the prior's.
    #: E.g. an empty stamp, a galaxy off its stamp, or every pixel masked.
    LOW_INFORMATION = 6


@jax.tree_util.register_static
@dataclass(frozen=True, eq=False)
class FitSpec:
    """What was fitted: the model, its fixed keyword arguments and the parameter layout.

    Static (no array leaves): it travels through ``jit``/``vmap`` untouched, and lets the
    bias engine re-evaluate the same model at the mode.
    """

    model: Callable
    model_kwargs: dict = field(default_factory=dict)
    names: tuple[str, ...] = ()
    shapes: tuple[tuple[int, ...], ...] = ()
    #: ``(ny, nx)`` of the fitted stamps (``None``: not recorded). The bias engine evaluates the
    #: model without an image, so it gives the noise as a map of this shape: a model reads its
    #: stamp shape from ``image`` or, failing that, from ``noise_sigma``.
    stamp: tuple[int, int] | None = None

    @property
    def flat_names(self) -> tuple[str, ...]:
        """Names of the flattened parameter vector, e.g. ``("e[0]", "e[1]", "size")``."""
        out = []
        for n, s in zip(self.names, self.shapes):
            k = int(np.prod(s)) if s else 1
            out += [n] if not s else [f"{n}[{i}]" for i in range(k)]
        return tuple(out)


class MapFit(NamedTuple):
    r"""Per-galaxy MAP/MLE results (leading axis: galaxies). A pytree: jit, vmap, save.

    Attributes:
        params: the mode in the model's own parameters, ``{site: (n, *site_shape)}``.
        flat: ``(n, k)`` the same, flattened in :attr:`FitSpec.flat_names` order.
        log_density: ``(n,)`` log joint density at the mode (log likelihood + log prior).
        grad_norm: ``(n,)`` Euclidean norm of ``∇_θ log p`` at the mode.
        decrement: ``(n,)`` Newton decrement ``λ² = g^T H^{-1} g`` at the mode.
        hessian: ``(n, k, k)`` ``-∇²_θ log p`` at the mode (the observed information; its
            inverse is the Laplace covariance).
        n_iter: ``(n,)`` Newton polishing iterations used after BFGS.
        best_start: ``(n,)`` index of the start that won.
        status: ``(n,)`` :class:`FitStatus` codes.
        noise_sigma: the pixel noise each galaxy was fitted with (broadcast to ``(n, ...)``;
            ``inf`` where a pixel did not count).
        spec: the static :class:`FitSpec`.
        s2n: ``(n,)`` S/N of the fitted model, $\nu = (\sum_p w_p\,\mu_p^2)^{1/2}$ with
            $w_p = 1/\sigma_p^2$ over the pixels that count (the paper's S/N at the truth;
            NaN for a non-Gaussian observation site).
        fisher: ``(n, k, k)`` the likelihood's Fisher information at the mode in the model's
            parameters, $F = J^\top W J$ with $J_{pj} = \partial\mu_p/\partial\theta_j$ (no
            prior; NaN for a non-Gaussian observation site).
    """

    params: dict
    flat: jax.Array
    log_density: jax.Array
    grad_norm: jax.Array
    decrement: jax.Array
    hessian: jax.Array
    n_iter: jax.Array
    best_start: jax.Array
    status: jax.Array
    noise_sigma: jax.Array
    spec: FitSpec
    s2n: jax.Array | None = None
    fisher: jax.Array | None = None

    @property
    def converged(self) -> jax.Array:
        """``(n,)`` boolean: status is CONVERGED."""
        return self.status == FitStatus.CONVERGED

    def ellipticity(self) -> jax.Array:
        """``(n, 2)`` fitted ellipticity of a galaxy model (fixed component filled in for 1-D fits)."""
        p = self.params
        if "e" in p:
            return p["e"]
        fixed = jnp.asarray(self.spec.model_kwargs.get("e_fixed", (0.0, 0.0)), dtype=float)
        if "e1" in p:
            return jnp.stack([p["e1"], jnp.broadcast_to(fixed[1], p["e1"].shape)], -1)
        if "e2" in p:
            return jnp.stack([jnp.broadcast_to(fixed[0], p["e2"].shape), p["e2"]], -1)
        raise ShapesValueError(f"this fit has no ellipticity site (sites: {self.spec.names})")

    def covariance(self) -> jax.Array:
        """``(n, k, k)`` Laplace covariance of the mode, the inverse of :attr:`hessian` (model parameters)."""
        return jnp.linalg.inv(self.hessian)

    def e_cov(self) -> jax.Array:
        """``(n, 2, 2)`` (``free="e"``) or ``(n, 1, 1)`` (one component) block of :meth:`covariance` for the ellipticity site."""
        idx = _site_index(self.spec, ELLIPTICITY_SITES)
        cov = self.covariance()
        return cov[:, idx[:, None], idx[None, :]]

    def status_names(self) -> list[str]:
        """Readable status per galaxy (``"CONVERGED"``, ``"ON_BOUNDARY"``, ...)."""
        return [FitStatus(int(s)).name for s in np.asarray(self.status)]

    def status_counts(self) -> dict[str, int]:
        """How many galaxies ended in each status."""
        s = np.asarray(self.status)
        return {st.name: int(np.sum(s == st.value)) for st in FitStatus}

    def to_dataset(self):
        """An ``xarray.Dataset`` with dimensions ``galaxy`` and ``param`` (ArviZ-friendly)."""
        import xarray as xr

        names = list(self.spec.flat_names)
        n = int(self.flat.shape[0])
        data = {
            "estimate": (("galaxy", "param"), np.asarray(self.flat)),
            "log_density": (("galaxy",), np.asarray(self.log_density)),
            "grad_norm": (("galaxy",), np.asarray(self.grad_norm)),
            "decrement": (("galaxy",), np.asarray(self.decrement)),
            "hessian": (("galaxy", "param", "param_b"), np.asarray(self.hessian)),
            "n_iter": (("galaxy",), np.asarray(self.n_iter)),
            "best_start": (("galaxy",), np.asarray(self.best_start)),
            "status": (("galaxy",), np.asarray(self.status)),
        }
        if self.s2n is not None:
            data["s2n"] = (("galaxy",), np.asarray(self.s2n))
        if any(k in self.spec.names for k in ELLIPTICITY_SITES):
            e = np.asarray(self.ellipticity())
            data["e1"], data["e2"] = (("galaxy",), e[:, 0]), (("galaxy",), e[:, 1])
            data["e_cov"] = (("galaxy", "e_param", "e_param_b"), np.asarray(self.e_cov()))
        data["flags"] = (("galaxy",), np.asarray(self.status))
        coords = {"galaxy": np.arange(n), "param": names, "param_b": names}
        ds = xr.Dataset(data, coords=coords)
        for k in ("status", "flags"):
            ds[k].attrs["flag_values"] = [s.value for s in FitStatus]
            ds[k].attrs["flag_meanings"] = " ".join(s.name for s in FitStatus)
        return ds



def _site_index(spec: FitSpec, sites: tuple[str, ...]) -> np.ndarray:
    """Positions in :attr:`FitSpec.flat_names` of the first of ``sites`` that was fitted."""
    flat = spec.flat_names
    for name in sites:
        if name in spec.names:
            return np.array([i for i, f in enumerate(flat) if f == name or f.startswith(name + "[")])
    raise ShapesValueError(f"this fit has none of the sites {sites} (sites: {spec.names})")


class GalaxyFit(NamedTuple):
    """One fitting path's result per galaxy: :class:`MapFit`'s fields but ``noise_sigma`` and
    ``spec`` (the same names and meanings; a leading galaxy axis once batched)."""

    params: dict
    flat: jax.Array
    log_density: jax.Array
    grad_norm: jax.Array
    decrement: jax.Array
    hessian: jax.Array
    n_iter: jax.Array
    best_start: jax.Array
    status: jax.Array
    s2n: jax.Array | None = None
    fisher: jax.Array | None = None
