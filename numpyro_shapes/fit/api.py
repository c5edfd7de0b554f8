"""The public entry point :func:`fit_map`: argument checks, the fast passes with their refits
and robust fallback, or the robust path, each run chunk by chunk through a cached compiled
runner, and the assembly of the :class:`~numpyro_shapes.fit.MapFit`."""

from __future__ import annotations

import dataclasses
import inspect
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._xla import opt_level_for
from ..errors import ShapesShapeError, ShapesValueError, check_image, check_integer, check_noise_sigma, require_x64
from ..inputs import as_stamps
from .contract import canonical_model
from .chunks import _FALLBACK_CHUNK, _REFIT_CHUNK, _rows, _run_chunks, _set_rows, auto_batch_size, chunk_size
from .fast import FastFit, FastSettings
from .per_galaxy import check_per_galaxy, row_kwargs, take_kwargs
from .screen import SCREEN_ROTATED_NEAR
from .problem import _spec_of
from .results import ELLIPTICITY_SITES, FitStatus, MapFit, _site_index
from .status import LOW_INFORMATION_SIGMA, e_information_sigma
from .robust import RobustSettings
from .runners import _check_fixed_scale, _fast_refusal, _runner


def fit_map(
    model: Callable,
    images: Any,
    *,
    noise_sigma: jax.Array | None = None,
    mask: jax.Array | None = None,
    weight: jax.Array | None = None,
    radii: tuple[float, ...] = (0.25, 0.5, 0.75, 0.9, 0.97),
    n_angles: int = 8,
    n_starts: int = 3,
    maxiter: int = 50,
    gtol: float = 1e-5,
    newton_steps: int | None = None,
    tol: float = 1e-16,
    boundary: float = 1e-3,
    edge_radii: tuple[float, ...] = (0.99, 0.995, 0.999),
    batch_size: int | str = "auto",
    key: jax.Array | None = None,
    nan_policy: str = "raise",
    method: str = "auto",
    iterations: int | None = None,
    exact_steps: int = 3,
    quick: tuple[int, int] | str | None = "auto",
    fallback: bool = True,
    coarse_kwargs: dict | str | None = "auto",
    screen_gap: float | None = 5.0,
    model_kwargs: dict | None = None,
    data_arg: str = "image",
    noise_arg: str | None = "noise_sigma",
    obs_site: str = "image",
    **kwargs: Any,
) -> MapFit:
    r"""Mode of the posterior (or likelihood) of ``model`` for one stamp or a batch.

    Args:
        model: a NumPyro model taking the data and the pixel noise as keywords (``data_arg``,
            ``noise_arg``) with an observed site ``obs_site`` (by default ``image``,
            ``noise_sigma`` and ``"image"``, as :func:`~numpyro_shapes.models.galaxy_model`;
            ``docs/byo_model.md``).
        images: ``(ny, nx)`` or ``(n, ny, nx)`` array, a ``numpy.ma.MaskedArray`` (masked
            pixels do not count), a ``galsim.Image`` or a list of them (their pixel scale is
            passed to the model as ``pixel_scale``; :func:`~numpyro_shapes.inputs.as_stamps`).
        noise_sigma: pixel noise (> 0; ``inf``: a pixel of zero weight): a scalar, ``(n,)``
            per galaxy, a ``(ny, nx)`` map, or ``(n, ny, nx)`` maps.
        mask: boolean ``(ny, nx)`` map or ``(n, ny, nx)`` maps (one per galaxy), ``True`` where
            a pixel is used; folded into ``noise_sigma`` as ``inf`` where ``False``.
        weight: instead of ``noise_sigma``: inverse-variance map(s) $w_p = 1/\sigma_p^2$,
            ``(ny, nx)`` or ``(n, ny, nx)``, with 0 for a bad pixel (a survey weight map).
            A pixel that does not count is left out of the fit and, through
            :attr:`MapFit.noise_sigma`, of the noise-bias correction; its value may be NaN.
            The model's observation must take ``inf`` noise as zero weight, as
            :func:`~numpyro_shapes.models.pixel_noise` does (``galaxy_model`` uses it).
        radii: radii of the polar grid of candidate ellipticities (1-D models: ``±radii``).
        n_angles: angles per radius of that grid.
        n_starts: BFGS runs per galaxy, from the best candidates (the log density is
            evaluated at every candidate: the adaptive-moments estimate, ``e = 0`` and the grid).
        maxiter: BFGS iteration limit per start.
        gtol: BFGS gradient tolerance (the basin only; Newton steps give the precision).
        newton_steps: Newton polishing steps after BFGS (default 6 for up to two free
            parameters, else 12).
        tol: convergence threshold on the Newton decrement ``λ²`` (posterior-width units).
        boundary: a fit with ``1 - |e| < boundary`` is flagged ``ON_BOUNDARY``.
        edge_radii: ellipticity moduli probed (16 angles each) after the fit: if the density
            there beats the mode found, the supremum is at the edge and the galaxy is flagged
            ``ON_BOUNDARY`` (``()`` switches the probe off).
        batch_size: galaxies per compiled chunk (bounds memory for large catalogues), or
            ``"auto"`` (default): :func:`auto_batch_size` of the number of free parameters and
            pixels, 512 for the paper's 2-free 10 x 10 stamps and 128 with 6 free. Chunks run
            on :func:`~numpyro_shapes.fit.chunks.default_threads` threads; the fastest chunk is the one whose derivative arrays (their size
            grows with free parameters x pixels) stay in cache (``docs/api/fit.md``).
        key: PRNG key for the median initialisation of non-ellipticity sites.
        nan_policy: ``"raise"`` (default) rejects NaN/inf pixels with a typed error;
            ``"flag"`` fits every stamp and flags those galaxies ``NON_FINITE``, leaving the
            rest of the batch untouched.
        method: ``"auto"`` (default): ``"fast"`` wherever the fast path can take the model
            (a Gaussian observation site whose sigma does not depend on the latents, and at
            most a scalar ``handlers.scale`` on it), else ``"robust"``. ``"robust"``: the
            candidate grid, NumPyro BFGS from the best ``n_starts``, Newton polish and the edge
            probe, for any model. ``"fast"``: two starts (moments, round), ``iterations``
            Levenberg–Marquardt steps on forward-mode Jacobians (the last ``exact_steps`` with
            the exact Hessian), the same diagnosis (no edge probe), the global-mode screen
            (``screen_gap``), and the robust path for every galaxy it leaves unconverged
            (``fallback``); a typed error for a model it cannot take.
            ``benchmarks/bench_global.py`` compares the two against an independent global
            search (``docs/api/fit.md``).
        iterations: steps of ``method="fast"`` (default 8 for up to two free parameters,
            else 16), the last ``exact_steps`` of them with the exact Hessian.
        exact_steps: exact-Hessian (Newton) steps at the end of ``method="fast"``.
        quick: ``(iterations, exact_steps)`` of a shorter first pass of ``method="fast"``:
            every galaxy is fitted with it first and only those it leaves short of
            ``CONVERGED`` (the same test, ``λ² < tol`` at the exact Hessian) are fitted again,
            from their starts, with ``iterations`` and ``exact_steps``. ``"auto"`` (default):
            ``(5, 2)`` for up to two free parameters, else ``(8, 2)``; ``None``: one pass.
            The refits run in chunks of ``min(batch_size, 256)`` whatever their number, so
            they add one compilation, not one per count.
        fallback: with ``method="fast"``, refit every galaxy that did not converge with
            ``method="robust"`` (so the flags are the robust path's).
        coarse_kwargs: with ``method="fast"``, model arguments that override ``model_kwargs``
            in the Gauss–Newton steps, for a cheaper model far from the mode (e.g.
            ``{"quad_order": 4}`` for :func:`~numpyro_shapes.models.galaxy_model`), and in
            the residual-curvature term $\sum_p w_p r_p\,\partial^2\mu_p$ of the exact
            steps (their objective, gradient and Gauss–Newton term are the model's as given).
            The diagnosis uses the model as given, so the mode, its Hessian and its status
            are the model's own. ``"auto"`` (default): the model's own
            ``coarse_kwargs`` attribute (``galaxy_model`` has ``{"quad_order": 4}``), unless
            ``model_kwargs`` sets any of those arguments itself, ``method`` is not ``"fast"``
            or ``exact_steps`` is 0; ``None``: no coarse steps.
        screen_gap: with ``method="fast"``, the global-mode screen
            (:mod:`~numpyro_shapes.fit.screen`): at each converged mode the objective is
            evaluated on a grid of ellipticities (spacing 0.15) with the other parameters at
            the mode; a grid local minimum away from the mode whose objective is within
            ``screen_gap`` (log-density units) of the mode's gets a fast fit of its own, and the
            higher mode wins. Two converged modes of equal density, or a second fit that does
            not converge, flag the galaxy ``MULTIMODAL`` (refitted by the robust path with
            ``fallback``). The grid is evaluated with the model's ``screen_kwargs`` attribute
            as model arguments (``galaxy_model``: ``{"quad_order": 2}``), unless
            ``model_kwargs`` sets any of them. ``None`` switches the screen off.
        model_kwargs: fixed keyword arguments of ``model`` (``flux=``, ``prior=``, ``free=``,
            ...), kept apart from the fitter's own options: a model keyword that is also an
            option of :func:`fit_map` (``mask``, ``key``, ``method``, ``tol``, ...) goes here.
        data_arg: the model's keyword for the stamp (default ``"image"``).
        noise_arg: the model's keyword for the pixel noise (default ``"noise_sigma"``), or
            ``None`` for a model that takes none (then no ``noise_sigma``, ``weight`` or
            ``mask`` is given: the noise is the model's own).
        obs_site: the name of the model's observed site (default ``"image"``). The fit's
            :attr:`~MapFit.spec` holds the model seen under the package's names
            (:func:`~numpyro_shapes.fit.contract.canonical_model`), so ``correct(fit)``
            and the posterior samplers use the same.
        **kwargs: more fixed keyword arguments of ``model`` (merged with ``model_kwargs``; a
            name in both is an error).

    Returns:
        :class:`MapFit` with a leading galaxy axis (length 1 for a single stamp).

    Raises:
        ShapesPrecisionError: x64 is off.
        ShapesValueError / ShapesShapeError: bad images or ``noise_sigma``.
    """
    args = dict(locals())
    return _fit_with(None, args.pop("model"), args.pop("images"), **args.pop("kwargs"), **args).fit


def _model_kwargs(given: dict | None, extra: dict) -> dict:
    """The model's keyword arguments: ``model_kwargs=`` and the other keywords, merged."""
    if given is not None and not isinstance(given, dict):
        raise ShapesValueError(f"model_kwargs must be a dict of the model's keyword arguments, got {type(given).__name__}")
    both = sorted(set(given or {}) & set(extra))
    if both:
        raise ShapesValueError(f"model argument(s) {both} given both in model_kwargs= and as keywords; give each once")
    return {**(given or {}), **extra}


def prepare(model: Callable, images: Any, noise_sigma: Any, mask: Any, weight: Any, model_kwargs: dict, *,
            data_arg: str = "image", noise_arg: str | None = "noise_sigma", obs_site: str = "image") -> tuple[Callable, Any, Any, dict]:
    """A model and its data as every entry point takes them (:func:`fit_map`, ``posterior.sample``):
    the model under the package's names (:func:`~numpyro_shapes.fit.contract.canonical_model`),
    the stamps as pixel values and one noise map (:func:`~numpyro_shapes.inputs.as_stamps`) and
    the model's keywords, with a ``galsim.Image``'s pixel scale as ``pixel_scale``.

    Returns:
        ``(model, images, noise_sigma, model_kwargs)``.
    """
    if noise_arg is None:
        if noise_sigma is not None or weight is not None or mask is not None:
            raise ShapesValueError("noise_arg=None (a model without a noise argument) takes no noise_sigma, weight or mask")
        noise_sigma = 1.0  # a placeholder the model never sees
    images, noise_sigma, model_kwargs = _inputs(model, images, noise_sigma, mask, weight, model_kwargs)
    return canonical_model(model, data_arg=data_arg, noise_arg=noise_arg, obs_site=obs_site), images, noise_sigma, model_kwargs


def _inputs(model: Callable, images: Any, noise_sigma: Any, mask: Any, weight: Any, model_kwargs: dict) -> tuple[Any, Any, dict]:
    """Images, masks and weights as :func:`_fit_map` takes them: pixel values and one noise map
    (``inf`` where a pixel does not count, :func:`~numpyro_shapes.inputs.as_stamps`), and a
    galsim.Image's pixel scale given to the model as ``pixel_scale``."""
    stamps = as_stamps(images, noise_sigma=noise_sigma, weight=weight, mask=mask)
    if stamps.pixel_scale is not None:
        given = model_kwargs.get("pixel_scale")
        if given is not None and not np.isclose(float(given), stamps.pixel_scale, rtol=1e-12, atol=0.0):
            raise ShapesValueError(f"pixel_scale={given!r} differs from the galsim.Image's pixel scale {stamps.pixel_scale!r}")
        params = inspect.signature(model).parameters
        takes = "pixel_scale" in params or any(p.kind is p.VAR_KEYWORD for p in params.values())
        if takes:
            model_kwargs = {**model_kwargs, "pixel_scale": stamps.pixel_scale}
        elif stamps.pixel_scale != 1.0:
            raise ShapesValueError(
                f"the galsim.Image has pixel scale {stamps.pixel_scale!r}, but the model takes no pixel_scale "
                "argument: give it one, or pass the image's array in the model's own pixel units")
    return stamps.images, stamps.noise_sigma, model_kwargs


class FitOptions(NamedTuple):
    """:func:`fit_map`'s options as given, with its defaults applied: every argument but the
    model, the data and the model's own arguments (the same names and meanings)."""

    radii: tuple
    n_angles: int
    n_starts: int
    maxiter: int
    gtol: float
    newton_steps: int | None
    tol: float
    boundary: float
    edge_radii: tuple
    batch_size: int | str
    key: jax.Array | None
    nan_policy: str
    method: str
    iterations: int | None
    exact_steps: int
    quick: Any
    fallback: bool
    coarse_kwargs: Any
    screen_gap: float | None


class FitRun(NamedTuple):
    """:func:`_fit_map`'s result."""

    fit: MapFit
    extra: Any  # at_mode's output per galaxy (None without at_mode)
    fast_rows: np.ndarray  # (n,) bool: rows whose result (and extra) is the fast path's


class _Batch(NamedTuple):
    """The checked inputs of a fit."""

    images: jax.Array  # (n, ny, nx) float64
    sig: jax.Array  # (n, ny, nx) per-galaxy noise maps, or a shared noise broadcasting to them
    per_gal: bool  # whether sig has a galaxy axis


def _fit_with(at_mode, model, images, **kwargs) -> FitRun:
    """:func:`_fit_map` with :func:`fit_map`'s arguments and defaults (``kwargs``: its options and the model's)."""
    bound = inspect.signature(fit_map).bind(model, images, **kwargs)
    bound.apply_defaults()
    a = dict(bound.arguments)
    model, images, noise_sigma, mask, weight, given, extra = (
        a.pop(k) for k in ("model", "images", "noise_sigma", "mask", "weight", "model_kwargs", "kwargs"))
    names = {k: a.pop(k) for k in ("data_arg", "noise_arg", "obs_site")}
    model, images, noise_sigma, model_kwargs = prepare(model, images, noise_sigma, mask, weight, _model_kwargs(given, extra), **names)
    return _fit_map(at_mode, model, images, noise_sigma, model_kwargs, FitOptions(**a))


def _batch(images, noise_sigma, nan_policy: str) -> _Batch:
    """Images as ``(n, ny, nx)`` float64 and the noise broadcast against them, checked."""
    if nan_policy == "raise":
        shape = check_image("images", images)
    else:  # non-finite stamps are fitted and come back flagged NON_FINITE
        shape = tuple(jnp.shape(images))
        if len(shape) not in (2, 3) or min(shape) == 0:
            raise ShapesShapeError(f"images must be 2-D or 3-D and non-empty, got shape {shape}")
    images = jnp.asarray(images, dtype=jnp.float64)
    if len(shape) == 2:
        images = images[None]
    n, ny, nx = images.shape
    check_noise_sigma("noise_sigma", noise_sigma)
    sig = jnp.asarray(noise_sigma, dtype=jnp.float64)
    if sig.ndim == 1:
        if sig.shape[0] != n:
            raise ShapesShapeError(f"noise_sigma of shape {sig.shape} must have one value per galaxy ({n})")
        sig = sig[:, None, None]
    try:
        sig = jnp.broadcast_to(sig, (n, ny, nx)) if sig.ndim == 3 else sig
        jnp.broadcast_shapes(sig.shape, (n, ny, nx))
    except ValueError:
        raise ShapesShapeError(f"noise_sigma of shape {jnp.shape(noise_sigma)} does not broadcast to images {(n, ny, nx)}") from None
    return _Batch(images, sig, sig.ndim == 3)


def _fit_map(at_mode, model, images, noise_sigma, model_kwargs, opts: FitOptions) -> FitRun:
    """:func:`fit_map`, plus ``at_mode`` (``method="fast"`` only; see
    :func:`~numpyro_shapes.fit.fast._fit_one_fast`).

    Returns:
        FitRun: ``(fit, extra, fast_rows)``: ``extra`` is ``at_mode``'s output per galaxy
        (``None`` without it, and where the robust path fitted every row) and ``fast_rows`` the ``(n,)`` mask of rows whose result (and
        ``extra``) is the fast path's; the others were refitted by the robust fallback and
        their ``extra`` is not theirs.
    """
    require_x64("fit_map")
    method, exact_steps, iterations, coarse_kwargs = opts.method, opts.exact_steps, opts.iterations, opts.coarse_kwargs
    if method not in ("auto", "robust", "fast"):
        raise ShapesValueError(f"method must be 'auto', 'fast' or 'robust', got {method!r}")
    if iterations is not None and (int(iterations) < 1 or not 0 <= int(exact_steps) <= int(iterations)):
        raise ShapesValueError(f"need iterations >= 1 and 0 <= exact_steps <= iterations, got {iterations!r}, {exact_steps!r}")
    if opts.nan_policy not in ("raise", "flag"):
        raise ShapesValueError(f"nan_policy must be 'raise' or 'flag', got {opts.nan_policy!r}")
    images, sig, per_gal = _batch(images, noise_sigma, opts.nan_policy)
    n, ny, nx = images.shape
    check_per_galaxy(model_kwargs, n)
    # the checks and the layout read the first galaxy's arguments; the fit keeps them all
    kwargs0 = row_kwargs(model_kwargs, 0)
    batch_size = opts.batch_size
    if not (isinstance(batch_size, str) and batch_size == "auto"):
        check_integer("batch_size", batch_size, minimum=1, note="or 'auto'")
    key = jax.random.PRNGKey(0) if opts.key is None else opts.key
    level = opt_level_for(n)  # a small call compiles its programs fast (numpyro_shapes._xla.SMALL_CALL_ROWS)

    # The first stamp, taken on the host: an eager ``images[0]`` compiles a slice for every new n.
    image0 = jax.device_put(np.asarray(images)[0])
    sig0 = jax.device_put(np.asarray(sig)[0]) if per_gal else sig
    spec = dataclasses.replace(_spec_of(model, kwargs0, image0, sig0, key), model_kwargs=dict(model_kwargs), stamp=(int(ny), int(nx)))
    refusal = None
    if method == "auto":  # the fast path wherever it can take the model
        refusal = _fast_refusal(model, kwargs0, image0, sig0, key)
        method = "fast" if refusal is None else "robust"
    if isinstance(coarse_kwargs, str):
        coarse_kwargs = _auto_coarse(coarse_kwargs, model, model_kwargs, method, exact_steps)
    if coarse_kwargs and method == "robust":
        raise ShapesValueError("coarse_kwargs applies to method='fast' only" if refusal is None else
                               f"coarse_kwargs applies to the fast path only, which cannot take this model: {refusal}")
    if isinstance(batch_size, str):
        batch_size = auto_batch_size(len(spec.flat_names), ny * nx)
    few = len(spec.flat_names) <= 2
    if iterations is None:
        iterations = max(8 if few else 16, int(exact_steps))
    newton_steps = (6 if few else 12) if opts.newton_steps is None else opts.newton_steps
    robust = RobustSettings(
        key=key, radii=tuple(float(r) for r in opts.radii), n_angles=int(opts.n_angles), n_starts=int(opts.n_starts),
        maxiter=int(opts.maxiter), gtol=float(opts.gtol), newton_steps=int(newton_steps), tol=float(opts.tol),
        boundary=float(opts.boundary), edge_radii=tuple(float(r) for r in opts.edge_radii),
    )
    if method == "fast":
        _check_fixed_scale(model, kwargs0, image0, sig0, key)
        coarse = tuple(sorted(dict(coarse_kwargs or {}).items()))
        if coarse and int(exact_steps) < 1:
            raise ShapesValueError("coarse_kwargs needs exact_steps >= 1 (the exact steps make the mode the model's own)")
        screen_gap = opts.screen_gap
        if screen_gap is not None:
            try:
                screen_gap = float(screen_gap)
            except (TypeError, ValueError):
                screen_gap = float("nan")
            if not screen_gap >= 0.0:
                raise ShapesValueError(f"screen_gap must be a number >= 0 (log-density units) or None, got {opts.screen_gap!r}")
        screen = None
        if screen_gap is not None and any(k in ELLIPTICITY_SITES for k in spec.names):
            own = dict(getattr(model, "screen_kwargs", None) or {})
            screen = () if any(k in model_kwargs for k in own) else tuple(sorted(own.items()))
        fast = FastSettings(key=key, iterations=int(iterations), tol=float(opts.tol), boundary=float(opts.boundary),
                            exact_steps=int(exact_steps), coarse=coarse, at_mode=at_mode, screen=screen)
        passes = [fast]
        q = _quick_schedule(opts.quick, few, int(iterations), int(exact_steps))
        if q is not None:
            passes.insert(0, fast._replace(iterations=q[0], exact_steps=q[1], judge_last=False))
        out, rows = None, np.arange(n)
        # Rows are gathered and scattered on the host: jnp's ``images[rows]`` and ``.at[rows].set``
        # would compile a small program for every new count of rows left to refit.
        host_images, host_sig = np.asarray(images), (np.asarray(sig) if per_gal else None)
        # Refits run in chunks of one fixed length, whatever the count of rows (one compilation),
        # no longer than the first pass's own: below _REFIT_CHUNK stamps every pass (and the
        # screen's second fits) runs the first pass's compiled program, its plan an argument.
        refit_bs = min(int(batch_size), _REFIT_CHUNK, chunk_size(n, int(batch_size)))
        no_starts = np.zeros((n, len(spec.flat_names)))  # the starts argument of a pass with none given
        for settings_k in passes:  # each pass refits, from its starts, what the last left unconverged
            refit = out is not None  # fixed-length chunks: one compilation however many rows come back
            imgs, sub = (host_images[rows], host_sig[rows] if per_gal else sig) if refit else (images, sig)
            bs = refit_bs if refit else int(batch_size)
            kw = take_kwargs(model_kwargs, rows) if refit else model_kwargs
            got = _run_chunks(_runner(model, kw, settings_k, per_gal, level), imgs, sub, per_gal, bs, exact=refit, rows=(no_starts[rows],))
            out = got if out is None else _set_rows(out, rows, got)
            rows = rows[np.asarray(got.fit.status) != FitStatus.CONVERGED]
            if not rows.size:
                break
        out, rows = _continue_unfinished(out, rows, fast, host_images, host_sig if per_gal else sig, per_gal, model, model_kwargs,
                                         refit_bs, level)
        if screen is not None:
            out, unresolved = _resolve_rivals(out, spec, fast, screen_gap, host_images, host_sig if per_gal else sig, per_gal,
                                              model, model_kwargs, refit_bs, level)
            rows = np.union1d(rows, unresolved)
        out, extra = out.fit, out.at_mode
        fast_rows = np.ones(n, bool)
        redo = rows
        if opts.fallback and redo.size:
            sub = host_sig[redo] if per_gal else sig
            bs = min(int(batch_size), _FALLBACK_CHUNK)  # fixed length: one compilation for any count
            again = _run_chunks(_runner(model, take_kwargs(model_kwargs, redo), robust, per_gal, level), host_images[redo], sub, per_gal, bs,
                                exact=True)
            held, held_extra = out, extra
            out = _set_rows(out, redo, again)
            fast_rows[redo] = False
            if screen is not None:  # the robust path's modes get the same screen
                out, extra, fast_rows = _screen_fallback(out, extra, again, redo, fast_rows, spec, fast, screen_gap, host_images,
                                                         host_sig if per_gal else sig, per_gal, model, model_kwargs, refit_bs, level)
                out, extra, fast_rows = _keep_held_modes(held, held_extra, out, extra, fast_rows, redo)
    else:
        out = _run_chunks(_runner(model, model_kwargs, robust, per_gal, level), images, sig, per_gal, int(batch_size))
        extra, fast_rows = None, np.zeros(n, bool)
    out = _flag_low_information(out, spec)
    out = jax.tree_util.tree_map(jax.device_put, out)
    # on the host: an eager broadcast compiles a small program for every new count of galaxies
    noise_out = sig if per_gal else jax.device_put(np.broadcast_to(np.asarray(sig), (n,) + sig.shape))
    return FitRun(MapFit(**out._asdict(), noise_sigma=noise_out, spec=spec), extra, fast_rows)


def _flag_low_information(out, spec):
    """``CONVERGED`` (or ``NOT_A_MAXIMUM``) rows whose ellipticity the likelihood cannot place
    within the unit disk become ``LOW_INFORMATION`` (:func:`~numpyro_shapes.fit.status.e_information_sigma`), after
    every pass, so the fast path does not refit them."""
    if out.fisher is None or not any(k in ELLIPTICITY_SITES for k in spec.names):
        return out
    status = np.array(out.status)
    sigma_e = e_information_sigma(out.fisher, _site_index(spec, ELLIPTICITY_SITES))
    # a flat likelihood has no strict maximum either: the lack of information is the reason
    low = np.isin(status, (FitStatus.CONVERGED, FitStatus.NOT_A_MAXIMUM)) & (sigma_e >= LOW_INFORMATION_SIGMA)
    if not low.any():
        return out
    status[low] = FitStatus.LOW_INFORMATION
    return out._replace(status=jnp.asarray(status, dtype=jnp.int32))


def _continue_unfinished(out: FastFit, rows: np.ndarray, fast: FastSettings, images: np.ndarray, sig, per_gal: bool,
                         model: Callable, model_kwargs: dict, batch_size: int, opt_level: int | None = None) -> tuple[FastFit, np.ndarray]:
    r"""The rows the fast passes left at ``MAX_ITERATIONS``, fitted on from their last iterate once
    (:func:`_continue_settings`: twice the iterations, :data:`CONTINUE_EXACT` of them exact,
    judged, screened) before anything goes to the robust fallback. At low S/N the full pass
    leaves some rows short of the convergence test ($\lambda^2 < $ ``tol``) a small step from
    their mode (an exact step takes the residual term's second derivatives of the mean from the
    coarse renderer, so near the mode it converges linearly, and the full pass's few exact steps
    can fall short); a pass with more exact steps finishes nearly all of them at a small
    fraction of the robust path's cost per galaxy (``docs/api/fit.md``).

    Returns:
        ``(out, rows)``: the updated result and the rows still unconverged (``rows`` itself where
        none was at ``MAX_ITERATIONS``)."""
    if not rows.size:
        return out, rows
    status = np.asarray(out.fit.status)[rows]
    flat = np.asarray(out.fit.flat)[rows]
    take = (status == FitStatus.MAX_ITERATIONS) & np.all(np.isfinite(flat), axis=1)
    go = rows[take]
    if not go.size:
        return out, rows
    got = _fit_from(flat[take], go, fast, images, sig, per_gal, model, model_kwargs, batch_size, opt_level,
                    settings=_continue_settings(fast))
    out = _set_rows(out, go, got)
    return out, rows[np.asarray(out.fit.status)[rows] != FitStatus.CONVERGED]


#: Exact steps (the model's own curvature, no coarse renderer) of :func:`_continue_unfinished`'s
#: pass, of its ``2 * iterations``: a row still moving after the full pass is close to its mode,
#: where the coarse Gauss-Newton steps no longer help and the exact ones converge quadratically.
CONTINUE_EXACT = 8


def _continue_settings(fast: FastSettings) -> FastSettings:
    """The pass of :func:`_continue_unfinished`: :func:`_rival_settings` with :data:`CONTINUE_EXACT`
    of its steps exact (fewer than all: a pass whose first step is exact is another program)."""
    rival = _rival_settings(fast)
    return rival._replace(exact_steps=min(max(int(rival.exact_steps), CONTINUE_EXACT), int(rival.iterations) - 1))


def _rival_settings(fast: FastSettings) -> FastSettings:
    """The pass of a fit from a given start: the full fast pass with twice its iterations (from a
    far start a fit needs more steps than from the moments), judged."""
    return fast._replace(given_start=True, judge_last=True, iterations=2 * fast.iterations)


def _tie_tol(lp: np.ndarray) -> np.ndarray:
    """The tolerance within which two log densities are equal: ``1e-9`` relative (at least
    ``1e-9``)."""
    return 1e-9 * np.maximum(1.0, np.abs(lp))


def _keep_held_modes(held, held_extra, out, extra, fast_rows: np.ndarray, redo: np.ndarray):
    """The screen's ``MULTIMODAL`` rows sent to the robust fallback (a second fit from a rival
    start that did not converge) keep the mode they held where the fallback's result has a lower
    log density: the fallback starts afresh and can settle on a lower mode than one the screen
    already found, and a lower mode never replaces a higher one. They stay ``MULTIMODAL``.

    Returns:
        ``(out, extra, fast_rows)`` updated."""
    lp_held = np.asarray(held.log_density)[redo]
    lp_new = np.asarray(out.log_density)[redo]
    tie_tol = _tie_tol(lp_held)
    back = (np.asarray(held.status)[redo] == FitStatus.MULTIMODAL) & np.isfinite(lp_held) & ~(lp_new > lp_held + tie_tol)
    if not back.any():
        return out, extra, fast_rows
    rows = redo[back]
    out = _set_rows(out, rows, _rows(held, rows))
    if extra is not None:
        extra = _set_rows(extra, rows, _rows(held_extra, rows))
    fast_rows = fast_rows.copy()
    fast_rows[rows] = True
    return out, extra, fast_rows


def _screen_fallback(out, extra, again, redo, fast_rows, spec, fast: FastSettings, screen_gap, images, sig, per_gal, model,
                     model_kwargs, batch_size, opt_level: int | None = None):
    """The global-mode screen of the robust fallback's converged modes: a fast pass started at
    each (it stays at that mode and screens it), then :func:`_resolve_rivals`. Rows whose pass
    converged (or came out ``MULTIMODAL``) take its result: the same mode or a higher one, now
    the fast path's, with its ``at_mode`` output in ``extra``. A pass that did not converge at
    the robust mode (``MAX_ITERATIONS`` a step from it) still evaluated the screen there: the
    robust mode is screened with it, and keeps the robust path's result (its ``at_mode`` is
    recomputed by the caller, as for every fallback row) unless a second fit finds a higher mode
    or the row comes out ``MULTIMODAL``.

    Returns:
        ``(out, extra, fast_rows)`` updated."""
    rows = redo[np.asarray(again.status) == FitStatus.CONVERGED]
    if not rows.size:
        return out, extra, fast_rows
    sub = sig[rows] if per_gal else sig
    got = _fit_from(np.asarray(out.flat)[rows], rows, fast, images, sig, per_gal, model, model_kwargs, batch_size, opt_level)
    held = _rows(out, rows)  # the robust modes
    stay = np.asarray(got.fit.status) != FitStatus.CONVERGED
    got = _screened_at_held(got, held, stay)
    got, unresolved = _resolve_rivals(got, spec, fast, screen_gap, images[rows], sub, per_gal, model, take_kwargs(model_kwargs, rows),
                                      batch_size, opt_level)
    status = np.array(got.fit.status)
    moved = np.any(np.asarray(got.fit.flat) != held.flat, axis=1)  # a second fit's higher mode replaced it
    settled = (status == FitStatus.CONVERGED) | (status == FitStatus.MULTIMODAL)
    keep = settled & (~stay | moved)
    flagged = rows[stay & ~moved & (status == FitStatus.MULTIMODAL)]  # the robust mode, now MULTIMODAL
    take = _rows(got, keep)
    out = _set_rows(out, rows[keep], take.fit)
    if flagged.size:
        out_status = np.array(out.status)
        out_status[flagged] = FitStatus.MULTIMODAL
        out = out._replace(status=out_status)
    if extra is not None:
        extra = _set_rows(extra, rows[keep], take.at_mode)
    fast_rows = fast_rows.copy()
    fast_rows[rows[keep]] = True
    return out, extra, fast_rows


def _screened_at_held(got: FastFit, held, stay: np.ndarray) -> FastFit:
    """``got`` (fast passes started at the robust modes ``held``) with the rows ``stay``, whose
    pass did not converge, holding the robust mode itself beside the screen the pass evaluated
    there: their rival fits then judge the robust mode."""
    if not stay.any():
        return got
    return got._replace(fit=_set_rows(got.fit, np.flatnonzero(stay), _rows(held, stay)))


def _fit_from(starts: np.ndarray, rows: np.ndarray, fast: FastSettings, images: np.ndarray, sig, per_gal: bool,
              model: Callable, model_kwargs: dict, batch_size: int, opt_level: int | None = None,
              settings: FastSettings | None = None) -> FastFit:
    """Fast fits of ``images[rows]`` started at ``starts`` (``(len(rows), k)``, the model's
    parameters, flat) with the screen's second-fit settings (:func:`_rival_settings`, or
    ``settings``: the same compiled program wherever they differ only in the plan's step
    counts), in fixed-length chunks: one compilation for any count of rows."""
    sub = sig[rows] if per_gal else sig
    settings = _rival_settings(fast) if settings is None else settings
    return _run_chunks(_runner(model, take_kwargs(model_kwargs, rows), settings, per_gal, opt_level), images[rows], sub, per_gal,
                       batch_size, exact=True, rows=(starts,))


def _resolve_rivals(out: FastFit, spec, fast: FastSettings, screen_gap: float, images: np.ndarray, sig, per_gal: bool,
                    model: Callable, model_kwargs: dict, batch_size: int, opt_level: int | None = None) -> tuple[FastFit, np.ndarray]:
    r"""The screen's second fits: from the grid's rival (:func:`_resolve_rival`), from its second
    rival (:func:`~numpyro_shapes.fit.screen.second_rival`), from the valley probe's point
    (:func:`~numpyro_shapes.fit.screen.valley_rival`), from the orientation ring's
    (:func:`~numpyro_shapes.fit.screen.ring_rival`), then from the mode's 90° rotation $-\hat e$ where its objective is within
    :data:`~numpyro_shapes.fit.screen.SCREEN_ROTATED_NEAR` of the mode's (and ``screen_gap``).

    Returns:
        ``(out, unresolved)``: as :func:`_resolve_rival`, the rows of both passes."""
    rounds = [("rival", screen_gap)]
    if out.rotated_gap is not None:
        rounds += [("second", screen_gap), ("valley", screen_gap), ("ring", screen_gap), ("rotated", min(screen_gap, SCREEN_ROTATED_NEAR))]
    unresolved = np.zeros(0, np.int64)
    for which, gap in rounds:
        out, rows = _resolve_rival(out, spec, fast, gap, images, sig, per_gal, model, model_kwargs, batch_size, which=which,
                                   opt_level=opt_level)
        unresolved = np.union1d(unresolved, rows)
    return out, unresolved


def _resolve_rival(out: FastFit, spec, fast: FastSettings, screen_gap: float, images: np.ndarray, sig, per_gal: bool,
                   model: Callable, model_kwargs: dict, batch_size: int, which: str = "rival",
                   opt_level: int | None = None) -> tuple[FastFit, np.ndarray]:
    """One round of the screen's second fits, and the pick between the two modes.

    Every converged row whose gap (``which``: ``"rival"``, the grid's rival basin, ``"second"``,
    its second rival, ``"valley"``, the valley probe's point, ``"ring"``, the orientation ring's,
    or ``"rotated"``, the mode's 90° rotation) is below ``screen_gap`` is fitted again from that
    start (the full fast pass with twice its iterations, judged); a second fit that ends
    unconverged goes on once more from its end point. The second mode replaces the first where it converged
    with a higher log density; where both converged at distinct modes of equal density (to
    ``1e-9`` relative), or the second fit did not converge, the row is flagged ``MULTIMODAL``,
    except where the second fit ran into the edge of the support (``ON_BOUNDARY``) below the
    first mode's density: that direction holds no higher mode, and the first mode stands.

    Returns:
        ``(out, unresolved)``: the updated result and the rows whose second fit did not converge
        (the robust fallback refits them).
    """
    status = np.asarray(out.fit.status)
    gaps, starts = getattr(out, which + "_gap"), getattr(out, which + "_start")
    cand = np.flatnonzero((status == FitStatus.CONVERGED) & (np.asarray(gaps) < screen_gap))
    if not cand.size:
        return out, cand
    got = _fit_from(np.asarray(starts)[cand], cand, fast, images, sig, per_gal, model, model_kwargs, batch_size, opt_level)
    lp1 = np.asarray(out.fit.log_density)[cand]
    tie_tol = _tie_tol(lp1)
    # a second fit not yet converged goes on once from its end point
    more = np.flatnonzero(np.asarray(got.fit.status) != FitStatus.CONVERGED)
    if more.size:
        on = _fit_from(np.asarray(got.fit.flat)[more], cand[more], fast, images, sig, per_gal, model, model_kwargs, batch_size, opt_level)
        got = _set_rows(got, more, on)
    lp2 = np.asarray(got.fit.log_density)
    status2 = np.asarray(got.fit.status)
    conv2 = status2 == FitStatus.CONVERGED
    # a second fit that ran into the edge of the support below the first mode's density found
    # no higher mode that way: the first mode stands (only an edge above it impugns the mode)
    edge_below = (status2 == FitStatus.ON_BOUNDARY) & (lp2 < lp1 - tie_tol)
    e_name = next(k for k in spec.names if k in ELLIPTICITY_SITES)
    e1 = np.asarray(out.fit.params[e_name])[cand].reshape(cand.size, -1)
    e2 = np.asarray(got.fit.params[e_name]).reshape(cand.size, -1)
    distinct = np.linalg.norm(e1 - e2, axis=1) > 1e-6
    higher = conv2 & (lp2 > lp1 + tie_tol)
    tie = conv2 & distinct & (np.abs(lp2 - lp1) <= tie_tol)
    out = _set_rows(out, cand[higher], _rows(got, higher))
    unsettled = ~conv2 & ~edge_below
    flag = cand[tie | unsettled]
    status = np.array(out.fit.status)
    status[flag] = FitStatus.MULTIMODAL
    out = out._replace(fit=out.fit._replace(status=status))
    return out, cand[unsettled]


def _auto_coarse(spec: str, model: Callable, model_kwargs: dict, method: str, exact_steps: Any) -> dict | None:
    """``coarse_kwargs="auto"``: the model's ``coarse_kwargs`` attribute where it applies, else ``None``."""
    if spec != "auto":
        raise ShapesValueError(f"coarse_kwargs must be 'auto', None or a dict of model arguments, got {spec!r}")
    own = dict(getattr(model, "coarse_kwargs", None) or {})
    try:
        exact = int(exact_steps)
    except (TypeError, ValueError):
        return None  # the caller's checks report a bad exact_steps
    if not own or method != "fast" or exact < 1 or any(k in model_kwargs for k in own):
        return None
    return own


def _quick_schedule(quick, few: bool, iterations: int, exact_steps: int) -> tuple[int, int] | None:
    """``(iterations, exact_steps)`` of the quick first pass, or ``None`` (no shorter pass to make)."""
    if isinstance(quick, str):
        if quick != "auto":
            raise ShapesValueError(f"quick must be 'auto', None or (iterations, exact_steps), got {quick!r}")
        quick = (5, 2) if few else (8, 2)
    if quick is None:
        return None
    try:
        q_it, q_ex = (int(v) for v in quick)
    except (TypeError, ValueError):
        raise ShapesValueError(f"quick must be 'auto', None or (iterations, exact_steps), got {quick!r}") from None
    if q_it < 1 or not 0 <= q_ex <= q_it:
        raise ShapesValueError(f"quick needs iterations >= 1 and 0 <= exact_steps <= iterations, got {quick!r}")
    return None if (q_it, q_ex) == (iterations, exact_steps) or q_it > iterations else (q_it, q_ex)

