"""Compilation of the package's own programs: ``jax.jit`` with XLA:CPU options chosen by measurement.

XLA:CPU (recent jaxlib versions) emits fused elementwise kernels with its newer "fusion emitters"
by default. For this package's programs (renders of small stamps built from ``erf``/``exp``,
their forward-mode derivatives, batched while loops) the older emitters compile faster and run
faster on CPU, with results equal to rounding (measured in ``docs/api/fit.md``).

:func:`jit` is ``jax.jit`` with ``compiler_options=CPU_COMPILER_OPTIONS`` when the default backend
is the CPU and this jaxlib accepts them (probed once by compiling a trivial function; an
unknown option raises there and the options are then dropped, never crashing). The options are
per-compilation, not global: nothing is changed for the user's own ``jax.jit`` functions, and
nothing happens at import (the probe runs at the first call). ``NUMPYRO_SHAPES_CPU_OPTIONS=0``
in the environment compiles with XLA's defaults instead.

**Batched LAPACK calls, one at a time.** The XLA:CPU runtime of jaxlib 0.10 and 0.11 deadlocks
when two independent batched LAPACK calls (a vmapped ``eigh`` beside a ``solve``, as in a
6-parameter fit) run at once: each call holds a thread of the intra-op pool while it waits for
its batch's tasks, queued on that same pool, so on a machine with as many such calls as cores
every thread waits (``tests/test_platform.py`` has the 10-line reproducer). On those versions
:func:`jit` evaluates the traced program through :func:`serialise_lapack`, which gives every
equation that calls LAPACK (directly or in a loop, branch or nested program) a data dependency
on the previous one, so that the runtime runs them in program order. The dependency is exact
arithmetic (``x - select(t > inf, x, 0)`` with ``t`` an element of the previous call's output:
always ``x``, for every ``t`` including NaN and inf) that XLA cannot fold away; an
``optimization_barrier`` does not serve, as XLA:CPU removes it before the runtime's dependency
analysis. Two such programs executing at once from two threads (the package runs chunks from
two threads) deadlock the same way, so on those versions a program that calls LAPACK also
executes under one process-wide lock, to completion: one at a time, whichever thread runs it.
``NUMPYRO_SHAPES_SERIAL_LAPACK=1`` (or ``0``) forces both on (off) for any version.
"""

from __future__ import annotations

import contextlib
import functools
import os
import threading
from pathlib import Path
from typing import Any, Callable

import jax
import jax.extend.core as jex
import jax.numpy as jnp
import numpy as np

#: XLA debug options used for the package's CPU compilations (see the module docstring).
CPU_COMPILER_OPTIONS: dict[str, Any] = {"xla_cpu_use_fusion_emitters": False}

_ENV = "NUMPYRO_SHAPES_CPU_OPTIONS"
_SERIAL_ENV = "NUMPYRO_SHAPES_SERIAL_LAPACK"

#: Primitives that XLA:CPU lowers to LAPACK (or BLAS) custom calls, batched over leading axes.
LAPACK_PRIMITIVES = frozenset({
    "cholesky", "cholesky_update", "eig", "eigh", "geqp3", "geqrf", "hessenberg", "householder_product",
    "lu", "ormqr", "qr", "schur", "svd", "symmetric_product", "triangular_solve", "tridiagonal",
    "tridiagonal_solve",
})

#: jaxlib versions (``[first, last)``) whose CPU runtime deadlocks on concurrent batched LAPACK calls.
DEADLOCKING_JAXLIB = ((0, 10), (0, 12))
_LOCK = threading.Lock()
#: Held while a program that calls LAPACK executes, where :func:`lapack_serialised`.
_LAPACK_EXECUTION = threading.RLock()


@functools.cache
def compiler_options() -> tuple[tuple[str, Any], ...]:
    """The options :func:`jit` passes to XLA here: ``CPU_COMPILER_OPTIONS`` on a CPU backend
    that accepts them, else none (also none when ``NUMPYRO_SHAPES_CPU_OPTIONS=0``)."""
    if os.environ.get(_ENV, "1") == "0" or jax.default_backend() != "cpu":
        return ()
    opts = dict(CPU_COMPILER_OPTIONS)
    try:  # AOT, so it compiles even when called while an outer function is being traced
        jax.jit(lambda x: x + 1, compiler_options=opts).lower(1.0).compile()
    except Exception:  # noqa: BLE001 - an older/newer jaxlib without these options
        return ()
    return tuple(sorted(opts.items()))


#: Environment variable naming the folder of JAX's persistent compilation cache that
#: :func:`enable_compilation_cache` (and so the ``numpyro-shapes`` command line) uses by default;
#: ``0``, ``off`` or an empty value: no cache.
CACHE_ENV = "NUMPYRO_SHAPES_COMPILE_CACHE"


def default_cache_dir() -> Path | None:
    """The compilation-cache folder used when none is given: ``$NUMPYRO_SHAPES_COMPILE_CACHE``
    if set (``None`` when it says ``0``/``off``/empty), else ``numpyro_shapes/jax`` under the
    user's cache folder (``$XDG_CACHE_HOME``, default ``~/.cache``)."""
    raw = os.environ.get(CACHE_ENV)
    if raw is not None:
        raw = raw.strip()
        return None if raw.lower() in ("", "0", "off", "false", "none") else Path(raw).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "numpyro_shapes" / "jax"


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Turn on JAX's persistent compilation cache in ``path`` (default :func:`default_cache_dir`).

    A later process that compiles the same program (same model configuration, chunk length,
    jax version and options) loads it from the folder instead of compiling it: the first
    :func:`~numpyro_shapes.fit.fit_map` of a process then costs the load, not the compilation.
    This sets process-wide JAX options (``jax_compilation_cache_dir`` and the thresholds, set
    to cache every program), so it is for applications to call; importing the package never
    does (the ``numpyro-shapes`` command line calls it unless ``--no-compile-cache``).

    Returns:
        The folder in use (created if missing), or ``None`` when ``path`` is ``None`` and
        ``$NUMPYRO_SHAPES_COMPILE_CACHE`` turns the cache off (nothing is changed then).
    """
    folder = Path(path).expanduser() if path is not None else default_cache_dir()
    if folder is None:
        return None
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder.resolve()))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder.resolve()


@functools.cache
def lapack_serialised() -> bool:
    """Whether :func:`jit` runs the LAPACK calls of a program one after another: on the CPU
    backend of a jaxlib in :data:`DEADLOCKING_JAXLIB`, unless ``NUMPYRO_SHAPES_SERIAL_LAPACK``
    says otherwise (``1``: always, ``0``: never)."""
    forced = os.environ.get(_SERIAL_ENV)
    if forced in ("0", "1"):
        return forced == "1"
    return jax.default_backend() == "cpu" and deadlocking_jaxlib()


def deadlocking_jaxlib() -> bool:
    """Whether the installed jaxlib is in :data:`DEADLOCKING_JAXLIB` (read from its version alone,
    without starting a backend)."""
    import jaxlib

    version = tuple(int(p) for p in jaxlib.__version__.split(".")[:2] if p.isdigit())
    first, last = DEADLOCKING_JAXLIB
    return first <= version < last


def _closed_jaxprs(value: Any) -> list:
    items = value if isinstance(value, (tuple, list)) else (value,)
    return [v for v in items if isinstance(v, jex.ClosedJaxpr)]


@functools.lru_cache(maxsize=4096)
def _calls_lapack(jaxpr: jex.Jaxpr) -> bool:
    """Whether ``jaxpr`` has a LAPACK equation, at any depth of its nested programs."""
    return any(_eqn_calls_lapack(eqn) for eqn in jaxpr.eqns)


def _eqn_calls_lapack(eqn) -> bool:
    return eqn.primitive.name in LAPACK_PRIMITIVES or any(
        _calls_lapack(c.jaxpr) for v in eqn.params.values() for c in _closed_jaxprs(v))


def _serialised_closed(closed: jex.ClosedJaxpr) -> jex.ClosedJaxpr:
    """``closed`` with its LAPACK equations chained (same signature); unchanged without any."""
    if not _calls_lapack(closed.jaxpr):
        return closed
    avals = [v.aval for v in closed.jaxpr.invars]
    specs = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=getattr(a, "weak_type", False)) for a in avals]
    return jax.make_jaxpr(lambda *a: _eval_serialised(closed.jaxpr, closed.consts, a))(*specs)


def _serialised_param(value: Any) -> Any:
    if isinstance(value, jex.ClosedJaxpr):
        return _serialised_closed(value)
    if isinstance(value, tuple) and any(isinstance(v, jex.ClosedJaxpr) for v in value):
        items = [_serialised_closed(v) if isinstance(v, jex.ClosedJaxpr) else v for v in value]
        return type(value)(*items) if hasattr(value, "_fields") else tuple(items)  # cond's branches, linear_solve's jaxprs
    return value


def _after(x: jax.Array, token: jax.Array) -> jax.Array:
    """``x``, exactly, but computed from ``token`` (a boolean that is always False)."""
    return x - jax.lax.select(jnp.broadcast_to(token, jnp.shape(x)), x, jnp.zeros_like(x))


def _token(outs: list) -> jax.Array | None:
    """``t > inf`` (always False, NaN included) for ``t`` the first element of the first
    non-empty real or complex output: it exists only once the equation has run."""
    for o in outs:
        if _is_float_array(o):
            return jnp.real(jnp.ravel(o)[0]) > jnp.inf
    return None


def _is_float_array(x: Any) -> bool:
    dtype = getattr(x, "dtype", None)
    return dtype is not None and jnp.issubdtype(dtype, jnp.inexact) and bool(np.prod(np.shape(x)))


def _eval_serialised(jaxpr: jex.Jaxpr, consts: Any, args: Any) -> list:
    """Evaluate ``jaxpr`` as ``jax.core.eval_jaxpr`` does, each LAPACK equation (or equation
    holding one) taking its first floating-point operand through :func:`_after` the previous one."""
    env: dict = {}

    def read(v):
        return v.val if isinstance(v, jex.Literal) else env[v]

    env.update(zip(jaxpr.constvars, consts))
    env.update(zip(jaxpr.invars, args))
    token = None
    for eqn in jaxpr.eqns:
        invals = [read(v) for v in eqn.invars]
        params = eqn.params
        lapack = _eqn_calls_lapack(eqn)
        if lapack:
            params = {k: _serialised_param(v) for k, v in params.items()}
            if token is not None:
                i = next((i for i, x in enumerate(invals) if _is_float_array(x)), None)
                if i is not None:
                    invals[i] = _after(invals[i], token)
        ctx = getattr(getattr(eqn, "ctx", None), "manager", None)
        with ctx if ctx is not None else contextlib.nullcontext():
            ans = eqn.primitive.bind(*invals, **eqn.primitive.get_bind_params(params))
        outs = list(ans) if eqn.primitive.multiple_results else [ans]
        if lapack:
            new_token = _token(outs)
            token = token if new_token is None else new_token
        env.update(zip(eqn.outvars, outs))
    return [read(v) for v in jaxpr.outvars]


def serialise_lapack(fun: Callable, seen: list | None = None) -> Callable:
    """``fun`` with its LAPACK calls in a chain of data dependencies (module docstring).

    Meant to be the function that ``jax.jit`` compiles: it traces ``fun`` on the traced
    arguments (other arguments, static ones, are closed over) and evaluates the program with the
    dependencies added. Results are the same bits as ``fun``'s. ``seen``, if given, gets
    ``True`` appended whenever a trace finds a LAPACK call."""

    @functools.wraps(fun)
    def run(*args: Any, **kwargs: Any) -> Any:
        leaves, tree = jax.tree_util.tree_flatten((args, kwargs))
        dynamic = [i for i, leaf in enumerate(leaves) if isinstance(leaf, jax.core.Tracer)]

        def of_dynamic(*values):
            new = list(leaves)
            for i, v in zip(dynamic, values):
                new[i] = v
            a, k = jax.tree_util.tree_unflatten(tree, new)
            return fun(*a, **k)

        closed, shapes = jax.make_jaxpr(of_dynamic, return_shape=True)(*(leaves[i] for i in dynamic))
        if seen is not None and _calls_lapack(closed.jaxpr):
            seen.append(True)
        out = _eval_serialised(closed.jaxpr, closed.consts, [leaves[i] for i in dynamic])
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(shapes), out)

    return run


def jit(fun: Callable | None = None, *, inline_when_traced: bool = False, **jit_kwargs: Any) -> Callable:
    """``jax.jit(fun, **jit_kwargs)`` compiled with :func:`compiler_options`.

    Usable as ``jit(f)``, ``jit(f, static_argnames=...)`` or as a decorator
    (``@jit`` / ``@jit(static_argnames=...)``). The ``jax.jit`` object is made at the first call
    (so the backend is not touched at import); calls inside an outer ``jit`` are traced into
    the outer program as usual: as a nested ``jit`` (traced once per abstract signature), or
    with ``inline_when_traced=True`` as ``fun``'s own operations, so that the outer program is
    the one it would be without this wrapper. The latter is for the functions a user also calls
    eagerly, on concrete arrays (one render, one shear estimate): there the call is one compiled
    program per static setting, instead of one small program compiled and dispatched per
    operation.
    """
    if fun is None:
        return lambda f: jit(f, inline_when_traced=inline_when_traced, **jit_kwargs)
    plain = jax.jit(fun, **jit_kwargs)  # nested calls: traced into the outer program
    state: dict = {}  # "compiled": the jax.jit object; "serial": lapack_serialised() then
    lapack: list = []  # non-empty once a trace of the serialised program met a LAPACK call
    traced: list = []  # non-empty after the first call of the serialised program

    @functools.wraps(fun)
    def call(*args: Any, **kwargs: Any) -> Any:
        if any(isinstance(a, jax.core.Tracer) for a in jax.tree_util.tree_leaves((args, kwargs))):
            return fun(*args, **kwargs) if inline_when_traced else plain(*args, **kwargs)
        if not state:
            with _LOCK:
                if not state:
                    opts = dict(compiler_options())
                    serial = lapack_serialised()
                    compiled = (jax.jit(serialise_lapack(fun, lapack), **jit_kwargs, compiler_options=opts) if serial
                                else jax.jit(fun, **jit_kwargs, compiler_options=opts) if opts else plain)
                    state.update(compiled=compiled, serial=serial)
        compiled = state["compiled"]
        try:
            if state["serial"] and (lapack or not traced):
                # a program with LAPACK calls (or not yet traced): executed alone, to the end
                with _LAPACK_EXECUTION:
                    out = jax.block_until_ready(compiled(*args, **kwargs))
                if not traced:
                    traced.append(True)
                return out
            return compiled(*args, **kwargs)
        except ValueError as err:  # called with constants while an outer function is traced
            if compiled is plain or "compiler_options" not in str(err):
                raise
            return plain(*args, **kwargs)

    return call
