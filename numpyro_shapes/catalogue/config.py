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
) -> CatalogueConfig:
    """A validated :class:`CatalogueConfig` (``peak`` defaults to 1 when ``flux`` is not given).

    Raises:
        ShapesValueError: an unknown estimator or free parameter, ``free`` without ``"e"``,
            both ``peak`` and ``flux``, a non-positive width/size/chunk size, or an unknown method.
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
    return CatalogueConfig(
        estimators=est, free=fr, sigma_e=_positive_float("sigma_e", sigma_e), size=_positive_float("size", size),
        peak=peak, flux=flux, method=method, chunk_size=int(chunk_size), seed=int(seed),
    )


def _config_json(config: CatalogueConfig) -> dict:
    d = config._asdict()
    d["estimators"], d["free"] = list(config.estimators), list(config.free)
    return d


def _flat_names(config: CatalogueConfig) -> tuple[str, ...]:
    names = {"centroid": ("centroid[0]", "centroid[1]"), "e": ("e[0]", "e[1]"), "flux": ("flux",), "size": ("size",)}
    return tuple(n for site in sorted(config.free) for n in names[site])
