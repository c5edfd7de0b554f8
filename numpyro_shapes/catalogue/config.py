r"""What a catalogue run fits to every stamp, and the columns that gives.

A :class:`CatalogueConfig` is JSON-serialisable and recorded in the run's manifest: two runs with
the same configuration on the same input write the same table. :func:`make_config` validates it
at the boundary; the column stems of its free parameters (``e1``, ``e2``, ``size``, ``flux``,
``dx``, ``dy``) are shared by the chunk fitter and the table writer.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Sequence

import numpy as np

from ..errors import ShapesValueError, check_integer

#: Galaxy profiles (``galaxy_model(profile=...)``; ``"sersic"`` with ``sersic_n``).
PROFILES = ("gauss", "exp", "dev", "sersic")
#: Estimators a catalogue can carry: the MAP under ``EllipticityPrior(sigma_e)`` and the MLE.
ESTIMATORS = ("map", "mle")
#: Parameters that can be free (``e`` always is); the others are fixed to the configuration.
FREE_PARAMETERS = ("e", "size", "flux", "centroid")
#: Column stems of the flattened fit parameters (``MapFit.spec.flat_names``), in table order.
_STEMS = {"e[0]": "e1", "e[1]": "e2", "size": "size", "flux": "flux", "centroid[0]": "dx", "centroid[1]": "dy"}
_STEM_ORDER = ("e1", "e2", "size", "flux", "dx", "dy")
_STATUS_WIDTH = 16  # bytes of the FITS status_name column (longest name: MAX_ITERATIONS)


class CatalogueConfig(NamedTuple):
    """What is fitted to every stamp (JSON-serialisable; recorded in the manifest).

    Attributes:
        estimators: subset of :data:`ESTIMATORS`, in column order.
        free: free parameters, a subset of :data:`FREE_PARAMETERS` containing ``"e"``.
        sigma_e: width of the MAP's :class:`~numpyro_shapes.distributions.EllipticityPrior`.
        size: scale length $r$ (pixels) when ``size`` is not free; also the S/N reference.
        peak: fixed peak surface brightness $I_0$ (flux follows $e$ and $r$:
            $S_T = \\pi r^2\\sqrt{1-|e|^2}\\,I_0$), or ``None`` when ``flux`` is given.
        flux: fixed total flux $S_T$ instead of ``peak``, or ``None``.
        method: :func:`~numpyro_shapes.fit.fit_map` method, ``"fast"`` (with the robust
            fallback for every fit that did not converge) or ``"robust"``.
        chunk_size: rows per chunk. The compiled batch length is ``fit_map``'s
            ``batch_size="auto"`` (:func:`~numpyro_shapes.fit.auto_batch_size` of the free
            parameters and the stamp shape), so it too is fixed by the configuration.
        seed: seed of the one PRNG key used for every chunk (median initialisation).
        profile: the galaxy profile, one of :data:`PROFILES` (``docs/realistic.md``); ``size``
            is then its half-light radius (``"gauss"``: the paper's scale length $r$).
        sersic_n: the Sérsic index of ``profile="sersic"`` (else ``None``).
        psf_sigma: a Gaussian PSF's width (pixels), or ``None``.
        psf: the PSF of every stamp of the input, as plain lists (:func:`psf_json`): a
            Gaussian mixture ``{"amplitudes": [L], "covariances": [L][2][2], "offsets": [L][2]
            or None}`` (a :class:`~numpyro_shapes.profiles.PSFMixture`), or a star image
            ``{"image": [py][px], "oversample": q}`` (a :class:`~numpyro_shapes.pixel_psf.PixelPSF`,
            convolved by FFT), or ``None``.
        psf_residual: when ``psf`` was fitted to the input's PSF image, the fit's max
            $|\text{model} - \text{star}|$ / peak (:class:`~numpyro_shapes.psf.PSFFit`).
    """

    estimators: tuple = ("map", "mle")
    free: tuple = ("e",)
    sigma_e: float = 0.3
    size: float = 1.2
    peak: float | None = 1.0
    flux: float | None = None
    method: str = "fast"
    chunk_size: int = 1024
    seed: int = 0
    profile: str = "gauss"
    sersic_n: float | None = None
    psf_sigma: float | None = None
    psf: dict | None = None
    psf_residual: float | None = None


def _as_names(name: str, value: Any) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [v.strip() for v in value.split(",") if v.strip()]
    try:
        out = tuple(str(v) for v in value)
    except TypeError:
        raise ShapesValueError(f"{name} must be a comma-separated string or a sequence of names, got {value!r}") from None
    return tuple(dict.fromkeys(out))  # dedupe, keep order


def _positive_float(name: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ShapesValueError(f"{name} must be a number > 0, got {value!r}") from None
    if not np.isfinite(v) or v <= 0:
        raise ShapesValueError(f"{name} must be finite and > 0, got {value!r}")
    return v


def make_config(
    *,
    estimators: str | Sequence[str] = ("map", "mle"),
    free: str | Sequence[str] = ("e",),
    sigma_e: float = 0.3,
    size: float = 1.2,
    peak: float | None = None,
    flux: float | None = None,
    method: str = "fast",
    chunk_size: int = 1024,
    seed: int = 0,
    profile: str = "gauss",
    sersic_n: float | None = None,
    psf_sigma: float | None = None,
    psf: Any = None,
    psf_residual: float | None = None,
) -> CatalogueConfig:
    """A validated :class:`CatalogueConfig` (``peak`` defaults to 1 when ``flux`` is not given).

    ``psf`` is a :class:`~numpyro_shapes.profiles.PSFMixture`, a
    :class:`~numpyro_shapes.pixel_psf.PixelPSF`, or their :func:`psf_json` lists.

    Raises:
        ShapesValueError: an unknown estimator, free parameter or profile, ``free`` without
            ``"e"``, both ``peak`` and ``flux``, both ``psf`` and ``psf_sigma``, ``sersic_n``
            without ``profile="sersic"`` (or outside its range), a non-positive
            width/size/chunk size, or an unknown method.
        ShapesShapeError: a ``psf`` mixture of inconsistent shapes, or a star image not 2-D.
    """
    est = _as_names("estimators", estimators)
    bad = [e for e in est if e not in ESTIMATORS]
    if not est or bad:
        raise ShapesValueError(f"estimators must be a non-empty subset of {ESTIMATORS}, got {list(est)!r}")
    fr = _as_names("free", free)
    bad = [f for f in fr if f not in FREE_PARAMETERS]
    if bad or "e" not in fr:
        raise ShapesValueError(f"free must contain 'e' and only names from {FREE_PARAMETERS}, got {list(fr)!r}")
    fr = tuple(f for f in FREE_PARAMETERS if f in fr)
    if peak is not None and flux is not None:
        raise ShapesValueError(f"give at most one of peak (peak surface brightness) and flux (total flux), got peak={peak!r}, flux={flux!r}")
    if flux is None:
        peak = 1.0 if peak is None else _positive_float("peak", peak)
    else:
        flux = _positive_float("flux", flux)
    if method not in ("fast", "robust"):
        raise ShapesValueError(f"method must be 'fast' or 'robust', got {method!r}")
    check_integer("chunk_size", chunk_size, minimum=1)
    if profile not in PROFILES:
        raise ShapesValueError(f"profile must be one of {PROFILES}, got {profile!r}")
    if profile == "sersic":
        from ..profiles import check_sersic_n

        check_sersic_n("sersic_n", sersic_n)
        sersic_n = float(sersic_n)
    elif sersic_n is not None:
        raise ShapesValueError(f"sersic_n applies to profile='sersic' only, got profile={profile!r}, sersic_n={sersic_n!r}")
    if psf is not None and psf_sigma is not None:
        raise ShapesValueError(f"give at most one of psf (a Gaussian mixture or a star image) and psf_sigma (a Gaussian), got both (psf_sigma={psf_sigma!r})")
    psf_sigma = None if psf_sigma is None else _positive_float("psf_sigma", psf_sigma)
    psf = None if psf is None else psf_json(psf)
    if psf_residual is not None:
        psf_residual = float(psf_residual)
    return CatalogueConfig(
        estimators=est, free=fr, sigma_e=_positive_float("sigma_e", sigma_e), size=_positive_float("size", size),
        peak=peak, flux=flux, method=method, chunk_size=int(chunk_size), seed=int(seed),
        profile=str(profile), sersic_n=sersic_n, psf_sigma=psf_sigma, psf=psf, psf_residual=psf_residual,
    )


def _is_per_object(psf: Any) -> bool:
    """The configuration's marker of one star per object, ``{"per_object": True, "oversample": q}``
    (each star's pixels by FFT), with ``"model": "mixture"`` and ``"components": L`` (or ``None``)
    for a Gaussian mixture fitted to each star: the stars are the input's, read with each
    chunk's stamps."""
    return isinstance(psf, dict) and bool(psf.get("per_object"))


def _per_object_mixture(psf: Any) -> bool:
    """The per-object marker asks for a mixture fitted to each star (not the star's pixels)."""
    return _is_per_object(psf) and psf.get("model", "pixel") == "mixture"


def _is_pixel(psf: Any) -> bool:
    from ..pixel_psf import PixelPSF

    return isinstance(psf, PixelPSF) or (isinstance(psf, dict) and "image" in psf)


def psf_json(psf: Any) -> dict:
    """A PSF as JSON lists (the configuration's ``psf``): a
    :class:`~numpyro_shapes.profiles.PSFMixture` as its amplitudes, covariances and offsets, a
    :class:`~numpyro_shapes.pixel_psf.PixelPSF` as its (unit-sum) image and ``oversample``."""
    if _is_per_object(psf):
        q = psf.get("oversample", 1)
        if isinstance(q, bool) or not isinstance(q, (int, np.integer)) or int(q) < 1:
            raise ShapesValueError(f"psf: a per-object PSF's oversample must be an integer >= 1, got {q!r}")
        model = psf.get("model", "pixel")
        if model not in ("pixel", "mixture"):
            raise ShapesValueError(f"psf: a per-object PSF's model must be 'pixel' or 'mixture', got {model!r}")
        if model == "pixel":
            return {"per_object": True, "oversample": int(q)}
        comps = psf.get("components")
        if comps is not None and (isinstance(comps, bool) or not isinstance(comps, (int, np.integer)) or int(comps) < 1):
            raise ShapesValueError(f"psf: a per-object mixture's components must be an integer >= 1 or None, got {comps!r}")
        return {"per_object": True, "oversample": int(q), "model": "mixture", "components": None if comps is None else int(comps)}
    if _is_pixel(psf):
        star = config_psf(psf)
        return {"image": np.asarray(star.image, float).tolist(), "oversample": int(star.oversample)}
    psf = psf_mixture(psf)
    return {"amplitudes": np.asarray(psf.amplitudes, float).tolist(),
            "covariances": np.asarray(psf.covariances, float).tolist(),
            "offsets": None if psf.offsets is None else np.asarray(psf.offsets, float).tolist()}


def psf_mixture(psf: Any):
    """The :class:`~numpyro_shapes.profiles.PSFMixture` of a configuration's ``psf`` lists
    (or a mixture, checked).

    Raises:
        ShapesValueError: not a mixture or a dict with ``amplitudes`` and ``covariances``;
            non-finite values.
        ShapesShapeError: inconsistent shapes.
    """
    from ..profiles import PSFMixture
    from ..psf import _check_psf

    if isinstance(psf, dict):
        try:
            amps, covs = np.asarray(psf["amplitudes"], float), np.asarray(psf["covariances"], float)
        except (KeyError, TypeError, ValueError):
            raise ShapesValueError("psf lists need numeric 'amplitudes' (L,) and 'covariances' (L, 2, 2), "
                                   f"got keys {sorted(psf)}") from None
        offs = psf.get("offsets")
        psf = PSFMixture(amps, covs, None if offs is None else np.asarray(offs, float))
    return _check_psf("psf", psf)


def config_psf(psf: Any):
    """The model's PSF of a configuration's ``psf`` lists: a
    :class:`~numpyro_shapes.pixel_psf.PixelPSF` for ``{"image", "oversample"}`` (or a
    ``PixelPSF``, checked), else the :class:`~numpyro_shapes.profiles.PSFMixture`
    (:func:`psf_mixture`).

    Raises:
        ShapesValueError / ShapesShapeError: as :func:`~numpyro_shapes.pixel_psf.pixel_psf` or
            :func:`psf_mixture`.
    """
    from ..pixel_psf import PixelPSF, check_pixel_psf, pixel_psf

    if isinstance(psf, PixelPSF):
        return check_pixel_psf("psf", psf)
    if isinstance(psf, dict) and "image" in psf:
        try:
            image = np.asarray(psf["image"], float)
        except (TypeError, ValueError):
            raise ShapesValueError("psf 'image' must be a numeric (py, px) array") from None
        return pixel_psf(image, psf.get("oversample", 1))
    return psf_mixture(psf)


def _config_json(config: CatalogueConfig) -> dict:
    d = config._asdict()
    d["estimators"], d["free"] = list(config.estimators), list(config.free)
    return d


def _flat_names(config: CatalogueConfig) -> tuple[str, ...]:
    names = {"centroid": ("centroid[0]", "centroid[1]"), "e": ("e[0]", "e[1]"), "flux": ("flux",), "size": ("size",)}
    return tuple(n for site in sorted(config.free) for n in names[site])
