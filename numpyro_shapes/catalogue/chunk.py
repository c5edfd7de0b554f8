r"""One chunk of stamps fitted: MAP and/or MLE, first-order correction, S/N and Laplace errors.

:func:`fit_chunk` runs :func:`~numpyro_shapes.fit.fit_map` and
:func:`~numpyro_shapes.bias.correct` (``order=1``),

$$
\hat\theta^{(1)} = \hat\theta - b^{(1)}(\hat\theta) - F^{-1}\nabla\log p_\text{prior}(\hat\theta),
$$

on rows ``[start, stop)`` of a source and returns the output columns. The Laplace errors are
$\sqrt{\mathrm{diag}\,H^{-1}}$ of the Hessian of $-\log p$ at the mode, the model S/N is
$\sqrt{\sum_i \mu_i(\hat\theta)^2/\sigma_i^2}$.
"""

from __future__ import annotations

import json

import numpy as np

from .._xla import jit
from ..errors import require_x64
from ..fit import FitStatus
from .config import (_STATUS_WIDTH, _STEM_ORDER, _STEMS, CatalogueConfig, _config_json, _flat_names, _is_per_object, _per_object_mixture,
                     config_psf, psf_mixture)
from .sources import StampSource

#: Fixed ``galaxy_model`` arguments by (configuration, estimator), built once per process.
_KWARGS: dict = {}
_NORMS: dict = {}  # S/N reference norms per (configuration, stamp shape)


def _model_kwargs(config: CatalogueConfig, estimator: str) -> dict:
    """Fixed ``galaxy_model`` arguments of an estimator, built once per process and reused
    (the fit and bias runners are cached on them: one compilation per configuration)."""
    key = (json.dumps(_config_json(config), sort_keys=True), estimator)
    if key not in _KWARGS:
        import numpyro.distributions as dist
        from numpyro.distributions import constraints

        from ..distributions import EllipticityPrior

        free = set(config.free)
        kw: dict = {"prior": EllipticityPrior(config.sigma_e) if estimator == "map" else None}
        kw["size"] = dist.ImproperUniform(constraints.positive, (), ()) if "size" in free else float(config.size)
        if "flux" in free:
            kw["flux"] = dist.ImproperUniform(constraints.positive, (), ())
        elif config.flux is not None:
            kw["flux"] = float(config.flux)
        else:
            kw["peak"] = float(config.peak)
        if "centroid" in free:
            kw["centroid"] = dist.ImproperUniform(constraints.real, (), (2,))
        kw.update(_profile_kwargs(config))
        _KWARGS[key] = kw
    return _KWARGS[key]


def _profile_kwargs(config: CatalogueConfig) -> dict:
    """``galaxy_model``'s profile and PSF arguments of a configuration (none for the paper's
    Gaussian without a PSF, so that configuration's compiled programs are unchanged)."""
    import jax.numpy as jnp

    from ..profiles import PSFMixture

    kw: dict = {}
    if config.profile != "gauss":
        kw["profile"] = config.profile
    if config.sersic_n is not None:
        kw["sersic_n"] = float(config.sersic_n)
    if config.psf_sigma is not None:
        kw["psf_sigma"] = float(config.psf_sigma)
    psf = None if _is_per_object(config.psf) else config.psf  # one star per object: fit_chunk reads them
    if psf is not None and "image" in psf:  # a star image, convolved by FFT
        kw["psf"] = config_psf(psf)  # a PixelPSF, its image already a JAX array
    elif psf is not None:
        mix = psf_mixture(psf)
        kw["psf"] = PSFMixture(jnp.asarray(mix.amplitudes), jnp.asarray(mix.covariances),
                               None if mix.offsets is None else jnp.asarray(mix.offsets))
    return kw


def _has_profile(config: CatalogueConfig) -> bool:
    """A profile or PSF beyond the paper's Gaussian without one."""
    return config.profile != "gauss" or config.psf_sigma is not None or config.psf is not None


def _reference_norm(config: CatalogueConfig, stamp_shape) -> float:
    r"""$\lVert I\rVert = (\sum_p I_p^2)^{1/2}$ of the S/N reference galaxy (the configured
    profile, size, brightness and PSF at ``e = (0.3, 0)``, centred), rendered by ``galaxy_model``
    once per configuration and stamp shape."""
    key = (json.dumps(_config_json(config), sort_keys=True), tuple(int(v) for v in stamp_shape))
    if key not in _NORMS:
        _NORMS[key] = _render_reference_norm(config, key[1])
    return _NORMS[key]


def _render_reference_norm(config: CatalogueConfig, stamp_shape: tuple) -> float:
    import jax.numpy as jnp
    from numpyro import handlers

    from ..models import galaxy_model

    kw = {k: v for k, v in _model_kwargs(config, "mle").items() if k not in ("prior", "size", "flux", "centroid")}
    kw["size"] = float(config.size)
    kw.update({"flux": float(config.flux)} if config.flux is not None else {"peak": float(config.peak)})
    model = handlers.substitute(handlers.seed(galaxy_model, 0), data={"e": jnp.array([0.3, 0.0])})
    tr = handlers.trace(model).get_trace(noise_sigma=1.0, shape=stamp_shape, **kw)
    return float(jnp.sqrt(jnp.sum(tr["image"]["fn"].base_dist.loc ** 2)))


def _reference_setup(config: CatalogueConfig, stamp_shape):
    """The S/N reference galaxy: the configured size and brightness at ``e = (0.3, 0)``."""
    from ..sims import Setup

    e_ref = (0.3, 0.0)
    peak = config.peak if config.flux is None else config.flux / (np.pi * config.size**2 * np.sqrt(1.0 - 0.09))
    return Setup(shape=tuple(int(v) for v in stamp_shape), size=config.size, peak=1.0 if peak is None else float(peak), e_ref=e_ref)


def _laplace_sd(hessian: np.ndarray) -> np.ndarray:
    """``sqrt(diag(H^{-1}))`` per row where ``H`` is finite and positive definite, else NaN."""
    n, k = hessian.shape[0], hessian.shape[-1]
    out = np.full((n, k), np.nan)
    ok = np.all(np.isfinite(hessian.reshape(n, -1)), axis=1)
    if ok.any():
        w, v = np.linalg.eigh(0.5 * (hessian[ok] + np.swapaxes(hessian[ok], -1, -2)))
        pd = np.all(w > 0, axis=-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            var = np.einsum("nij,nj->ni", v**2, 1.0 / w)
        sd = np.where(pd[:, None], np.sqrt(np.where(pd[:, None], var, 1.0)), np.nan)
        out[ok] = sd
    return out


def fit_chunk(source: StampSource, config: CatalogueConfig, start: int, stop: int) -> dict[str, np.ndarray]:
    """Fit rows ``[start, stop)`` of ``source``: the output columns, ``{name: (m,) array}``.

    A pure function of those rows and ``config`` (one fixed PRNG key, the compiled batch
    length :func:`~numpyro_shapes.fit.auto_batch_size` of the free parameters and the stamp
    shape): the same rows give the same bits in any process. A stamp
    with any non-finite pixel is not fitted: its row gets status ``NON_FINITE``, NaN estimates
    and ``valid = False`` (it is replaced by another stamp of the chunk inside the compiled
    batch, so the batch shape, and hence every other row, is unchanged).
    See :func:`column_descriptions` for the columns.

    Raises:
        ShapesPrecisionError: x64 is off.
    """
    import jax

    from ..bias import correct
    from ..fit import fit_map
    from ..models import galaxy_model
    from ..sims import snr_for_noise_sigma

    require_x64("fit_chunk")
    chunk = source.read(start, stop)
    m = chunk.images.shape[0]
    images, sigma = chunk.images, chunk.noise_sigma
    if np.ndim(sigma) >= 2 and not np.all(np.isfinite(sigma)):
        # a zero weight (sigma = inf) marks a pixel that does not count: its value may be NaN
        images = np.where(np.isfinite(np.broadcast_to(sigma, images.shape)), images, 0.0)
    finite = np.all(np.isfinite(images.reshape(m, -1)), axis=1)
    if not finite.all() and finite.any():
        j = int(np.flatnonzero(finite)[0])
        images = np.where(finite[:, None, None], images, images[j])
        sigma = np.where(finite.reshape((m,) + (1,) * (sigma.ndim - 1)), sigma, sigma[j])

    cols: dict[str, np.ndarray] = {"row": np.arange(start, stop, dtype=np.int64), "id": chunk.ids}
    # with noise maps, or one star per object, the S/N is the first estimator's fitted model's
    per_pixel = source.per_pixel_noise or _is_per_object(config.psf)
    if per_pixel:
        cols["noise_sigma"] = 1.0 / np.sqrt(np.mean(1.0 / sigma.reshape(m, -1) ** 2, axis=1))
    else:
        cols["noise_sigma"] = np.asarray(sigma, dtype=np.float64)
        if _has_profile(config):  # rendered by the model
            cols["snr"] = _reference_norm(config, source.stamp_shape) / np.asarray(sigma, dtype=np.float64)
        else:
            cols["snr"] = np.asarray(snr_for_noise_sigma(sigma, _reference_setup(config, source.stamp_shape)))
    key = jax.random.PRNGKey(config.seed)
    own_psf, psf_ok = {}, np.ones(m, bool)
    if _per_object_mixture(config.psf):
        own_psf, usable, cols["psf_residual"] = _objects_mixtures(config, source.read_psf(start, stop), finite)
        finite = finite & usable
        from ..psf import PSF_RESIDUAL_LIMIT

        # a star its mixture does not follow: the fit runs, its correction is not valid
        psf_ok = cols["psf_ok"] = cols["psf_residual"] <= PSF_RESIDUAL_LIMIT
    elif _is_per_object(config.psf):
        own_psf, usable = _objects_stars(source, start, stop, int(config.psf.get("oversample", 1)), finite)
        finite = finite & usable
    for est in config.estimators:
        p = est
        if finite.any():
            fit = fit_map(galaxy_model, images, noise_sigma=sigma, method=config.method, batch_size="auto",
                          key=key, nan_policy="flag", **_model_kwargs(config, est), **own_psf)
            cor = correct(fit, order=1)
            names = fit.spec.flat_names
            flat, hess = np.asarray(fit.flat), np.asarray(fit.hessian)
            est_c, noise_b, prior_b = np.asarray(cor.estimate), np.asarray(cor.noise), np.asarray(cor.prior)
            valid = np.asarray(cor.valid) & finite & psf_ok
            status = np.where(finite, np.asarray(fit.status), FitStatus.NON_FINITE).astype(np.int16)
            lp, gn, dec = (np.where(finite, np.asarray(a, dtype=np.float64), np.nan) for a in (fit.log_density, fit.grad_norm, fit.decrement))
            nit = np.where(finite, np.asarray(fit.n_iter), 0).astype(np.int32)
            snr_m = np.where(finite, np.asarray(fit.s2n), np.nan)  # the fitted model's S/N, MapFit.s2n
            sd = _laplace_sd(hess)
            flat = np.where(finite[:, None], flat, np.nan)
            sd = np.where(finite[:, None], sd, np.nan)
        else:  # nothing to fit in this chunk
            names = _flat_names(config)
            k = len(names)
            flat = sd = est_c = noise_b = prior_b = np.full((m, k), np.nan)
            valid = np.zeros(m, bool)
            status = np.full(m, FitStatus.NON_FINITE, np.int16)
            lp = gn = dec = snr_m = np.full(m, np.nan)
            nit = np.zeros(m, np.int32)
        # corrections exist only for valid fits (a replaced non-finite stamp is not valid)
        est_c = np.where(valid[:, None], est_c, np.nan)
        noise_b = np.where(valid[:, None], noise_b, np.nan)
        prior_b = np.where(valid[:, None], prior_b, np.nan)
        idx = {_STEMS[nm]: i for i, nm in enumerate(names)}
        stems = [s for s in _STEM_ORDER if s in idx]
        for s in stems:
            cols[f"{p}_{s}"] = flat[:, idx[s]]
        for s in stems:
            cols[f"{p}_{s}_err"] = sd[:, idx[s]]
        for s in stems:
            cols[f"{p}_{s}_corr"] = est_c[:, idx[s]]
        for s in stems:
            cols[f"{p}_{s}_bias"] = noise_b[:, idx[s]]
        if est == "map":
            for s in stems:
                cols[f"{p}_{s}_bias_prior"] = prior_b[:, idx[s]]
        cols[f"{p}_log_density"] = lp
        cols[f"{p}_grad_norm"] = gn
        cols[f"{p}_decrement"] = dec
        cols[f"{p}_n_iter"] = nit
        cols[f"{p}_status"] = status
        cols[f"{p}_status_name"] = np.array([FitStatus(int(s)).name for s in status], dtype=f"U{_STATUS_WIDTH}")
        cols[f"{p}_valid"] = valid
        cols[f"{p}_snr_model"] = snr_m
    if per_pixel:  # S/N of the first estimator's fitted model over the noise (maps)
        cols["snr"] = cols[f"{config.estimators[0]}_snr_model"]
    order = ["row", "id", "snr", "noise_sigma"] + (["psf_residual", "psf_ok"] if "psf_residual" in cols else [])
    out = {k: cols[k] for k in order}
    out.update({k: v for k, v in cols.items() if k not in order})
    for c in source.meta_columns:
        out[_meta_name(c, out)] = chunk.meta[c]
    return out


def _star_totals(stars: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each star's total over its finite pixels, ``(m,)``, and whether it is usable: every pixel
    finite and a positive total."""
    m = stars.shape[0]
    total = np.sum(np.where(np.isfinite(stars), stars, 0.0).reshape(m, -1), axis=1)
    return total, np.all(np.isfinite(stars.reshape(m, -1)), axis=1) & (total > 0)


def _objects_stars(source: StampSource, start: int, stop: int, oversample: int, finite: np.ndarray) -> tuple[dict, np.ndarray]:
    """``({"psf": per_galaxy(PixelPSF)}, usable)``: the stars of rows ``[start, stop)``, each
    normalised to unit sum, and which rows have a usable star (finite, total flux > 0). A row
    whose star is not usable is not fitted (status ``NON_FINITE``, like a stamp with a NaN
    pixel); its slot in the compiled batch takes another row's star, so no other row changes."""
    import jax.numpy as jnp

    from ..fit import per_galaxy
    from ..pixel_psf import PixelPSF

    stars = source.read_psf(start, stop)
    m = stars.shape[0]
    total, usable = _star_totals(stars)
    good = usable & finite
    if good.any() and not good.all():
        j = int(np.flatnonzero(good)[0])
        stars, total = np.where(good[:, None, None], stars, stars[j]), np.where(good, total, total[j])
    elif not good.any():  # nothing is fitted in this chunk
        stars, total = np.ones_like(stars), np.full(m, float(stars[0].size))
    return {"psf": per_galaxy(PixelPSF(jnp.asarray(stars / total[:, None, None]), int(oversample)))}, usable


def _objects_mixtures(config: CatalogueConfig, stars: np.ndarray, finite: np.ndarray) -> tuple[dict, np.ndarray, np.ndarray]:
    r"""``({"psf": per_galaxy(PSFMixture), "quad_order": q}, usable, residual)``: a Gaussian
    mixture fitted to each star of the chunk (:func:`~numpyro_shapes.psf.fit_psf_image`, the
    configuration's ``components``, the star's pixel ``1 / oversample`` of the stamps'), one
    quadrature order for every object and component, and each fit's residual (NaN where there
    is no fit).

    A row is usable where its star is finite with positive flux and its fit ran (a fit that
    raises leaves only its own object unfitted, status ``NON_FINITE``); its slot in the compiled
    batch takes another row's mixture, so no other row changes. A star whose mixture's residual
    is above :data:`~numpyro_shapes.psf.PSF_RESIDUAL_LIMIT` is flagged, not silently used: its
    object is fitted through that mixture, but :func:`fit_chunk` writes ``psf_ok`` false and
    ``valid`` false for it (so no shear averages it), and one
    :class:`~numpyro_shapes.errors.PSFFitWarning` per chunk counts such stars.

    The order $q = \max_{i,j} q_{ij}$ over objects $i$ and galaxy-by-PSF components $j$ of
    ``galaxy_model``'s own orders for each object's mixture (``models._default_quad_order``):
    a traced per-object PSF has no concrete value from which the model could choose them, and one
    order for the chunk keeps its programs few (chunks whose narrowest PSF needs the same order
    share one compilation)."""
    import warnings

    import jax.numpy as jnp

    from ..errors import PSFFitWarning, ShapesShapeError, ShapesValueError
    from ..fit import per_galaxy
    from ..models import _default_quad_order, _profile_mixture
    from ..profiles import PSFMixture
    from ..psf import DEFAULT_PSF_COMPONENTS, PSF_RESIDUAL_LIMIT, fit_psf_image

    m = stars.shape[0]
    comps = config.psf.get("components") or DEFAULT_PSF_COMPONENTS
    scale = 1.0 / int(config.psf.get("oversample", 1))
    _, usable = _star_totals(stars)
    residual = np.full(m, np.nan)
    fits: dict[int, PSFMixture] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PSFFitWarning)  # counted below, once for the chunk
        for i in np.flatnonzero(usable & finite):
            try:
                got = fit_psf_image(stars[i], n_components=int(comps), pixel_scale=scale)
            except (ShapesValueError, ShapesShapeError):
                usable[i] = False
                continue
            fits[int(i)], residual[i] = got.psf, float(got.residual)
    poor = int(np.sum(residual > PSF_RESIDUAL_LIMIT))
    if poor:
        warnings.warn(f"{poor} of {m} stars: the PSF mixture's residual is above {PSF_RESIDUAL_LIMIT:g}, so those objects are "
                      "not valid (columns psf_residual, psf_ok); for PSFs with rings use psf_model='pixel'", PSFFitWarning, stacklevel=2)
    if not fits:  # nothing is fitted in this chunk: any mixture of the right structure fills the batch
        from ..psf import moffat_psf

        fits[0] = moffat_psf(3.5, 2.0, n_components=int(comps))
    first = fits[next(iter(fits))]
    rows = [fits.get(i, first) for i in range(m)]
    offsets = None if any(r.offsets is None for r in rows) else jnp.asarray(np.stack([np.asarray(r.offsets) for r in rows]))
    psf = PSFMixture(jnp.asarray(np.stack([np.asarray(r.amplitudes) for r in rows])),
                     jnp.asarray(np.stack([np.asarray(r.covariances) for r in rows])), offsets)
    size = _model_kwargs(config, config.estimators[0])["size"]
    mixture = _profile_mixture(config.profile, config.sersic_n)
    q = max(int(np.max(_default_quad_order(size, None, 1.0, mixture, fits[i]))) for i in fits)
    return {"psf": per_galaxy(psf), "quad_order": q}, usable, residual


def _meta_name(c: str, existing) -> str:
    return f"meta_{c}" if c in existing or c in ("row", "id") else c
