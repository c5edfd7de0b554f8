"""The compiled fits and their caches: one jitted, vmapped program per model, static model
arguments and settings, reused by every chunk and every later call with the same ones.

**Cache keys hold what they name.** A key names the model (and any argument compared by identity:
a callable, a tracer, an object without a value fingerprint) by :class:`_Ref`, which compares by
identity and holds a strong reference. An ``id`` alone could be reused by a new object once the
old one is garbage-collected, and the new model would be handed the old one's compiled program;
with the object held by its key, no other object can have its ``id`` while the entry exists.
Models are usually module-level functions and the caches are bounded (:data:`_MAX_RUNNERS`), so
the references cost nothing that matters; a ``weakref`` with a callback removing the entry would
also serve, but not every object can be weakly referenced and the callback would mutate the
caches from inside the garbage collector.
"""

from __future__ import annotations

import hashlib
import sys
from functools import partial
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import numpyro

from .._xla import jit
from ..errors import ShapesValueError
from .chunks import _WARM, Runner
from .fast import FastSettings, _fast_path_refusal, _fit_one_fast, split_plan
from .per_galaxy import per_galaxy_leaves, split_per_galaxy
from .robust import RobustSettings, _robust_batch


class _Ref:
    """An object in a cache key, by identity (``is``, not ``==``), held by a strong reference."""

    __slots__ = ("obj",)

    def __init__(self, obj: Any):
        self.obj = obj

    def __hash__(self) -> int:
        return id(self.obj)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _Ref) and other.obj is self.obj

    def __repr__(self) -> str:
        return f"_Ref({self.obj!r})"


def _freeze(obj: Any) -> Any:
    """A hashable fingerprint of model arguments (values, not identities, where possible; an
    identity is held by :class:`_Ref`, so it cannot be reused while the fingerprint exists)."""
    if obj is None or isinstance(obj, (str, bool, int, float, complex)):
        return (type(obj).__name__, obj)
    if isinstance(obj, tuple) and hasattr(obj, "_asdict"):  # a NamedTuple, e.g. a path's settings
        return ("namedtuple", _type_name(obj), _freeze(obj._asdict()))
    if isinstance(obj, (tuple, list)):
        return ("seq", tuple(_freeze(o) for o in obj))
    if isinstance(obj, dict):
        return ("dict", tuple(sorted((str(k), _freeze(v)) for k, v in obj.items())))
    if isinstance(obj, (np.ndarray, jax.Array, np.generic)):
        if isinstance(obj, jax.core.Tracer):
            return ("id", _Ref(obj))
        a = np.asarray(obj)
        return ("array", a.shape, str(a.dtype), a.tobytes())
    if isinstance(obj, numpyro.distributions.Distribution):
        # by field name: NumPyro flattens the fields in the order of a set, which differs between
        # processes, and the fingerprint must name the same program in every process (_stable_key)
        cls = type(obj)
        data, aux = obj.tree_flatten()
        return ("dist", _type_name(obj), _named(cls.gather_pytree_data_fields(), data), _named(cls.gather_pytree_aux_fields(), aux))
    leaves, treedef = jax.tree_util.tree_flatten(obj)
    if not (len(leaves) == 1 and leaves[0] is obj):  # another registered pytree, e.g. a Transform
        return ("pytree", _type_name(obj), str(treedef), tuple(_freeze(v) for v in leaves))
    if callable(obj):
        return ("callable", _Ref(obj))
    return ("id", _Ref(obj))


def _named(names: tuple, values: tuple) -> tuple:
    return tuple(sorted(((str(n), _freeze(v)) for n, v in zip(names, values)), key=lambda p: p[0]))


def _type_name(obj: Any) -> str:
    return f"{type(obj).__module__}.{type(obj).__qualname__}"


def _package_function(obj: Any) -> str | None:
    """``module.name`` of a module-level function of this package (found again by that name in a
    later process, its code in the package's source digest), else ``None``."""
    mod, name = getattr(obj, "__module__", None) or "", getattr(obj, "__qualname__", None) or ""
    if not (mod == "numpyro_shapes" or mod.startswith("numpyro_shapes.")) or "<" in name:
        return None
    found = sys.modules.get(mod)
    for part in name.split("."):
        found = getattr(found, part, None)
    return f"{mod}.{name}" if found is obj else None


def _stable_key(key: Any) -> str | None:
    """A compiled fit's cache key as a string that names the same program in any process (for
    the store of :func:`~numpyro_shapes.enable_compilation_cache`), or ``None`` where the key
    holds an object known only by its identity: a user's model or any other callable, which a
    later process could not be sure to find unchanged."""

    def text(obj: Any) -> str:
        if isinstance(obj, _Ref):
            name = _package_function(obj.obj)
            if name is None:
                raise LookupError
            return f"fn:{name}"
        if isinstance(obj, tuple):
            return "(" + ",".join(text(o) for o in obj) + ")"
        if isinstance(obj, bytes):
            return "b:" + hashlib.sha256(obj).hexdigest()
        if obj is None or isinstance(obj, (str, bool, int, float, complex)):
            return repr(obj)
        raise LookupError

    try:
        return text(key)
    except LookupError:
        return None


def _split_distributions(kwargs: dict) -> tuple[dict, dict]:
    """Model arguments that are Distributions with array parameters, or image PSFs
    (:class:`~numpyro_shapes.pixel_psf.PixelPSF`), passed to the compiled fit as traced
    pytrees (so priors that differ only in their parameters, e.g. ``σ_e = 0.3`` and ``0.2``,
    and stars of one stamp shape, e.g. one per survey file, share one compilation), vs the
    rest (static: part of the compilation key, since a model may need their concrete values,
    as ``galaxy_model`` does with a fixed ``size``)."""
    from ..pixel_psf import PixelPSF

    traced, static = {}, {}
    for k, v in kwargs.items():
        leaves = jax.tree_util.tree_leaves(v) if isinstance(v, (numpyro.distributions.Distribution, PixelPSF)) else None
        if leaves is not None and all(isinstance(a, (jax.Array, np.ndarray)) and not isinstance(a, jax.core.Tracer) for a in leaves):
            traced[k] = v
        else:
            static[k] = v
    return traced, static


#: Compiled fits by (model, static arguments, traced argument names, settings, per-galaxy
#: noise, method); the oldest goes when :data:`_MAX_RUNNERS` are held.
_RUNNERS: dict = {}
_MAX_RUNNERS = 32


def _runner(model: Callable, kwargs: dict, settings: RobustSettings | FastSettings, per_gal: bool,
            opt_level: int | None = None) -> Runner:
    """A jitted, vmapped fit of a chunk, ``run(images, sig[, x_start])``, compiled once per model, static
    arguments and settings (cached on their values); Distribution arguments are traced. The
    settings' type picks the path: :class:`RobustSettings` or :class:`FastSettings`. A fast
    pass's :class:`~numpyro_shapes.fit.fast.FastPlan` is an argument of its program, not part
    of the key (:func:`~numpyro_shapes.fit.fast.split_plan`): the passes of a call share it.
    :class:`~numpyro_shapes.fit.per_galaxy.PerGalaxy` arguments (one value per galaxy; ``kwargs``
    must then be the arguments of exactly the images the runner is given) are row arguments of
    the program (:attr:`Runner.per_rows`), batched with the images; their structure is in the key.
    ``opt_level``: XLA's optimisation level of the program (``numpyro_shapes._xla.opt_level_for``
    the call's row count; ``None``: XLA's default), in the key where it is given."""
    shared, _ = split_per_galaxy(kwargs)
    rows, per_tree = per_galaxy_leaves(kwargs)
    traced, static = _split_distributions(shared)
    method = "robust" if isinstance(settings, RobustSettings) else "fast"
    plan = None
    if method == "fast":  # every pass of a call (quick, full, second fits) runs one program
        settings, first_exact, plan = split_plan(settings)
    key = (_Ref(model), _freeze(static), tuple(sorted(traced)), _freeze(settings), per_gal, method) + ((first_exact,) if plan is not None else ())
    if rows:  # per-galaxy arguments: their names and structure (their values are row arguments)
        key = key + (("per_galaxy", str(per_tree)),)
    if opt_level is not None:
        key = key + (("opt_level", int(opt_level)),)
    if key not in _RUNNERS:
        if method == "robust":

            def robust_fit(images, sig, dists, *per_rows):  # named: compilation logs say which program
                per = jax.tree_util.tree_unflatten(per_tree, per_rows) if per_rows else {}
                return _robust_batch(images, sig, per_gal=per_gal, model=model, kwargs={**static, **dists}, opts=settings, per=per)

        else:

            def fast_fit(images, sig, dists, plan, starts, *per_rows):  # starts: (n, k), read where plan.given_start
                def one(image, s, start, *row):
                    kw = {**static, **dists, **(jax.tree_util.tree_unflatten(per_tree, row) if row else {})}
                    return _fit_one_fast(image, s, start, plan, model=model, kwargs=kw, opts=settings, first_exact=first_exact)

                return jax.vmap(one, in_axes=(0, 0 if per_gal else None, 0) + (0,) * len(per_rows))(images, sig, starts, *per_rows)

        if len(_RUNNERS) >= _MAX_RUNNERS:
            old = next(iter(_RUNNERS))
            _RUNNERS.pop(old)
            _WARM.difference_update({w for w in _WARM if w[0] == old})  # a new jit object traces again
        _RUNNERS[key] = jit(robust_fit if method == "robust" else fast_fit, store_key=_stable_key(key), opt_level=opt_level)
    return Runner(key, _RUNNERS[key], traced, plan, rows)


#: :func:`_check_fixed_scale`'s verdicts by (model, arguments, stamp shape, noise shape).
_FIXED_SCALE: dict = {}


def _fast_refusal(model, kwargs, image, noise_sigma, key) -> str | None:
    """Why ``method="fast"`` cannot fit this model (``None`` if it can): a Gaussian observation
    whose sigma does not depend on the latents, and a scalar ``handlers.scale`` (if any) on the
    image site, which it folds into its pixel weights.

    The check traces and differentiates the model once, in one small compiled probe
    (:func:`~numpyro_shapes.fit.fast._fast_path_refusal`); its answer is cached per model,
    arguments and stamp shape, so repeated calls (chunks, S/N points) pay it once. The arguments
    a fit traces (:func:`_split_distributions`) enter the key by their shapes only: the answer
    is about the model's structure, not a prior's parameters or a star's pixels."""
    traced, static = _split_distributions(kwargs)
    leaves, tree = jax.tree_util.tree_flatten(traced)
    ck = (_Ref(model), _freeze(static), str(tree), tuple((np.shape(a), str(jnp.result_type(a))) for a in leaves),
          tuple(np.shape(image)), tuple(np.shape(noise_sigma)))
    if ck not in _FIXED_SCALE:
        if len(_FIXED_SCALE) >= _MAX_RUNNERS:
            _FIXED_SCALE.pop(next(iter(_FIXED_SCALE)))
        _FIXED_SCALE[ck] = _fast_path_refusal(model, kwargs, image, noise_sigma, key)
    return _FIXED_SCALE[ck]


def _check_fixed_scale(model, kwargs, image, noise_sigma, key) -> None:
    """:func:`_fast_refusal` as a typed error (``method="fast"`` asked for explicitly)."""
    reason = _fast_refusal(model, kwargs, image, noise_sigma, key)
    if reason is not None:
        raise ShapesValueError(reason)
