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
``NUMPYRO_SHAPES_SERIAL_LAPACK=1`` (or ``0``) forces both on (off) for any version. With at
most two free parameters (the paper's model) the fast fit's programs (its Newton steps, its
diagnosis and ``fit_and_correct``'s first-order terms) call no LAPACK at all: their 2 x 2
matrices have closed forms (:mod:`numpyro_shapes._linalg`), so those programs run beside each
other from both threads on every version.

**Stored programs.** JAX's persistent compilation cache skips the compilation of a program in a
later process, not its tracing and lowering, which for a fit of the paper's model take longer
than loading the compiled program (``docs/performance.md``). With
:func:`enable_compilation_cache`, a :func:`jit` function made with a ``store_key`` (the fits'
compiled chunks, :mod:`numpyro_shapes.fit.runners`) is also kept in the cache folder as a
``jax.export`` artefact, the serialised StableHLO of the traced program, one file per key and
argument signature: a later process deserialises it and compiles it (a cache hit) without
tracing the model. The file name is a digest of everything the program depends on: the key
(the model, a module-level function of this package, and its settings, by value), the
arguments' tree and abstract values, the jax and jaxlib versions, the backend, the compiler
options, the LAPACK ordering above, and the package's own source files, so that any change to
the package's code makes new files instead of reusing old ones. Such a program is compiled
from its exported form in every process, stored or not (without the cache it is exported in
memory only), so that a process with the store and one without run the same compiled program
and compute the same bits (XLA compiles the exported module, a call of the traced function,
not always to the same machine code as the traced function itself: at XLA's optimisation
level 0 the last bits of a Hessian differed). A function without a key (a user's model, whose
code a later process could not be sure to find unchanged) or whose program cannot be exported
(a host callback) runs as an ordinary ``jax.jit`` function.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import os
import pickle
import sys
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
    return tuple(sorted(CPU_COMPILER_OPTIONS.items())) if _cpu_accepts(CPU_COMPILER_OPTIONS) else ()


def _cpu_accepts(opts: dict[str, Any]) -> bool:
    """Whether the package's options apply here (a CPU backend, ``NUMPYRO_SHAPES_CPU_OPTIONS``
    not ``0``) and XLA accepts ``opts``: a trivial function compiled with them, ahead of time (so
    it compiles even when called while an outer function is being traced); an unknown option
    raises there, never later."""
    if os.environ.get(_ENV, "1") == "0" or jax.default_backend() != "cpu":
        return False
    try:
        jax.jit(lambda x: x + 1, compiler_options=opts).lower(1.0).compile()
    except Exception:  # noqa: BLE001 - an older/newer jaxlib without these options
        return False
    return True


#: Calls of at most this many rows (galaxies) compile the package's programs for them at XLA's
#: LLVM optimisation level 0 (:func:`opt_level_for`): a fit program compiles in about half the
#: time of XLA's default level (3) and runs about 3x slower, a fraction of a second for this
#: many stamps, so a first call is faster. Larger calls (and every chunk of a catalogue, 1024
#: rows) keep XLA's default, where running dominates. The two levels give the same results to
#: rounding (XLA compiles without fast-math at both); measured in ``docs/performance.md``.
SMALL_CALL_ROWS = 128


def opt_level_for(n_rows: int) -> int | None:
    """The XLA optimisation level of the programs a call of ``n_rows`` rows compiles: ``0`` up to
    :data:`SMALL_CALL_ROWS` (a first call compiles in about half the time), else ``None``
    (XLA's default). ``None`` for every call where ``XLA_FLAGS`` sets a level
    (``--xla_backend_optimization_level``): that level is then the user's choice for every
    program, and small and large calls share their compiled programs (the test run sets 0)."""
    if "--xla_backend_optimization_level=" in os.environ.get("XLA_FLAGS", ""):
        return None
    return 0 if int(n_rows) <= SMALL_CALL_ROWS else None


def program_options(opt_level: int | None = None) -> tuple[tuple[str, Any], ...]:
    """:func:`compiler_options` with XLA's LLVM optimisation level ``opt_level`` added (``None``:
    none added): on a CPU backend that accepts the option, unless ``NUMPYRO_SHAPES_CPU_OPTIONS=0``
    or :func:`compiler_options` sets a level already."""
    opts = dict(compiler_options())
    if opt_level is not None and _level_accepted():
        opts.setdefault("xla_backend_optimization_level", int(opt_level))
    return tuple(sorted(opts.items()))


@functools.cache
def _level_accepted() -> bool:
    """Whether this CPU backend takes ``xla_backend_optimization_level`` per compilation (probed
    once, on its own: a jaxlib may accept it and refuse ``CPU_COMPILER_OPTIONS``)."""
    return _cpu_accepts({"xla_backend_optimization_level": 0})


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


def enable_compilation_cache(path: str | os.PathLike | None = None, *, programs: bool = True) -> Path | None:
    """Turn on JAX's persistent compilation cache in ``path`` (default :func:`default_cache_dir`).

    A later process that compiles the same program (same model configuration, chunk length,
    jax version and options) loads it from the folder instead of compiling it: the first
    :func:`~numpyro_shapes.fit.fit_map` of a process then costs the load, not the compilation.
    This sets process-wide JAX options (``jax_compilation_cache_dir`` and the thresholds, set
    to cache every program), so it is for applications to call; importing the package never
    does (the ``numpyro-shapes`` command line calls it unless ``--no-compile-cache``).

    With ``programs=True`` (default) the package's fits are also kept there as traced programs
    (``jax.export`` artefacts in the ``programs`` subfolder, module docstring of
    ``numpyro_shapes._xla``), so a later process does not trace the model either
    (first-call times in ``docs/api/fit.md``). The files are named by a digest of the package's source, the jax
    version and the fit's settings; a program is never reused across versions of either.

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
    _STORE["dir"] = (folder / STORED_PROGRAMS).resolve() if programs else None
    return folder.resolve()


#: Subfolder of the compilation cache that holds the stored programs (module docstring).
STORED_PROGRAMS = "programs"

#: ``dir``: where :func:`jit` stores and finds programs (``None``: nowhere); ``loaded`` and
#: ``stored``: the digests (file names) of the programs this process read and wrote.
_STORE: dict = {"dir": None, "loaded": set(), "stored": set()}

#: Stored programs of this process by digest: a :class:`_StoredProgram`, or ``None`` for a
#: signature whose program could not be exported (it runs as a plain ``jax.jit`` function).
_STORED: dict = {}
_MAX_STORED = 64
_STORE_LOCK = threading.RLock()


class _StoredProgram:
    """A program loaded from (or just written to) the store: its compiled call and output tree."""

    __slots__ = ("call", "out_tree", "lapack")

    def __init__(self, call: Callable, out_tree: Any, lapack: bool):
        self.call, self.out_tree, self.lapack = call, out_tree, lapack


@jax.tree_util.register_pytree_node_class
class _CanonicalDist:
    """A NumPyro Distribution as a pytree whose leaves come in the sorted order of its data
    fields' names, and its other fields sorted likewise: NumPyro flattens a Distribution in the
    iteration order of a set of names, which differs between processes (string hashing is
    seeded per process), so the plain pytree would name and order a stored program's arguments
    differently in a later process."""

    def __init__(self, cls: type, names: tuple, values: tuple, aux: tuple):
        self.cls, self.names, self.values, self.aux = cls, names, values, aux

    def tree_flatten(self):
        return self.values, (self.cls, self.names, self.aux)

    @classmethod
    def tree_unflatten(cls, meta, values):
        return cls(meta[0], meta[1], tuple(values), meta[2])


def _is_distribution(x: Any) -> bool:
    mod = sys.modules.get("numpyro.distributions")
    return mod is not None and isinstance(x, mod.Distribution)


def _canonical(tree: Any) -> Any:
    """``tree`` with every Distribution (at any depth) as a :class:`_CanonicalDist`."""

    def conv(x):
        if not _is_distribution(x):
            return x
        data, aux = x.tree_flatten()
        cls = type(x)
        names, aux_names = cls.gather_pytree_data_fields(), cls.gather_pytree_aux_fields()
        if not (len(set(names)) == len(names) == len(data) and len(set(aux_names)) == len(aux_names) == len(aux)):
            return x  # a layout of its own (a user's subclass): left as it flattens itself
        data = sorted(zip(names, data), key=lambda p: p[0])
        aux = tuple(sorted(zip(aux_names, aux), key=lambda p: p[0]))
        return _CanonicalDist(cls, tuple(n for n, _ in data), tuple(_canonical(v) for _, v in data), aux)

    return jax.tree_util.tree_map(conv, tree, is_leaf=_is_distribution)


def _restored(tree: Any) -> Any:
    """The inverse of :func:`_canonical`: each :class:`_CanonicalDist` as its Distribution."""

    def back(x):
        if not isinstance(x, _CanonicalDist):
            return x
        values, aux = dict(zip(x.names, (_restored(v) for v in x.values))), dict(x.aux)
        return x.cls.tree_unflatten(tuple(aux[n] for n in x.cls.gather_pytree_aux_fields()),
                                    tuple(values[n] for n in x.cls.gather_pytree_data_fields()))

    return jax.tree_util.tree_map(back, tree, is_leaf=lambda x: isinstance(x, _CanonicalDist))


@functools.cache
def _package_digest() -> str:
    """SHA-256 of the package's source files (their paths and bytes)."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def _signature_digest(store_key: str, tree: Any, leaves: list) -> str | None:
    """The stored program's file name for these arguments, or ``None`` (a leaf without an
    abstract value, e.g. a string: no stored program)."""
    try:
        typeof = getattr(jax, "typeof", None) or jax.core.get_aval  # jax.typeof: jax >= 0.4.36
        avals = tuple((tuple(a.shape), str(a.dtype), bool(getattr(a, "weak_type", False))) for a in map(typeof, leaves))
    except TypeError:
        return None
    import jaxlib

    sig = (store_key, str(tree), avals, jax.__version__, jaxlib.__version__, jax.default_backend(), compiler_options(),
           lapack_serialised(), bool(jax.config.jax_enable_x64), str(jax.config.jax_default_matmul_precision),
           sys.version_info[:2], _package_digest())
    return hashlib.sha256(repr(sig).encode()).hexdigest()[:40]


def _stored_program(fun: Callable, store_key: str, tree: Any, leaves: list, options: tuple = ()) -> _StoredProgram | None:
    """The exported program of ``fun`` at these arguments, compiled with ``options``: this
    process's, or loaded from the store, or traced and exported now (and written to the store,
    where there is one). ``None`` where it cannot be exported (it then runs as a plain
    ``jax.jit`` function). The stored file is the same for every ``options`` (it holds the
    traced program, not the compiled one)."""
    digest = _signature_digest(store_key, tree, leaves)
    if digest is None:
        return None
    key = (digest, options)
    if key in _STORED:
        return _STORED[key]
    with _STORE_LOCK:
        if key in _STORED:
            return _STORED[key]
        folder = _STORE["dir"] if _can_serialise() else None
        path = None if folder is None else folder / f"{digest}.jaxexport"
        program = _load_program(path, options) if path is not None and path.exists() else None
        if program is not None:
            _STORE["loaded"].add(digest)
        else:
            try:
                exported, out_tree, lapack = _export_program(fun, tree, leaves)
            except Exception:  # noqa: BLE001 - not exportable (e.g. a host callback): plain jax.jit
                program = None
            else:
                program = _StoredProgram(_compiled_call(exported, options), out_tree, lapack)
                if path is not None and _write_record(path, exported, out_tree, lapack):
                    _STORE["stored"].add(digest)
        if len(_STORED) >= _MAX_STORED:  # the oldest goes (with its compiled executable)
            _STORED.pop(next(iter(_STORED)))
        _STORED[key] = program
        return program


@functools.cache
def _can_serialise() -> bool:
    """Whether ``jax.export`` can serialise here (it needs the ``flatbuffers`` package)."""
    import importlib.util

    return importlib.util.find_spec("flatbuffers") is not None


def _compiled_call(exported: Any, options: tuple = ()) -> Callable:
    opts = dict(options)
    return jax.jit(exported.call, compiler_options=opts) if opts else jax.jit(exported.call)


def _load_program(path: Path, options: tuple = ()) -> _StoredProgram | None:
    """A stored program read back (``None`` for an unreadable file, which is then written anew)."""
    from jax import export

    try:
        record = _RecordUnpickler(io.BytesIO(path.read_bytes())).load()
        exported = export.deserialize(bytearray(record["exported"]))
    except Exception:  # noqa: BLE001 - a truncated or foreign file
        return None
    return _StoredProgram(_compiled_call(exported, options), record["out_tree"], bool(record["lapack"]))


class _RecordUnpickler(pickle.Unpickler):
    """Reads a stored program's record (a dict of bytes, a bool and the output's ``PyTreeDef``)
    and refuses every other global: a file planted in a shared cache folder cannot make the
    load call anything but JAX's pytree reconstruction and the package's own result classes."""

    def find_class(self, module: str, name: str) -> Any:
        pytree = (module.startswith("jaxlib.") or module.startswith("jax.")) and name in ("PyTreeDef", "default_registry")
        ours = module == "numpyro_shapes" or module.startswith("numpyro_shapes.")
        if not (pytree or ours):
            raise pickle.UnpicklingError(f"a stored program names {module}.{name}")
        found = super().find_class(module, name)
        if ours and not isinstance(found, type):
            raise pickle.UnpicklingError(f"a stored program names {module}.{name}, not a class")
        return found


def _export_program(fun: Callable, tree: Any, leaves: list) -> tuple[Any, Any, bool]:
    """Trace ``fun`` (through :func:`serialise_lapack` where :func:`lapack_serialised`) and
    export it: ``(exported, output tree, whether it calls LAPACK)``."""
    from jax import export

    lapack: list = []
    target = serialise_lapack(fun, lapack) if lapack_serialised() else fun
    out_tree: list = []

    def flat(*values):
        args, kwargs = _restored(jax.tree_util.tree_unflatten(tree, values))
        out, treedef = jax.tree_util.tree_flatten(target(*args, **kwargs))
        out_tree.append(treedef)
        return out

    flat.__name__ = flat.__qualname__ = getattr(fun, "__name__", "flat")  # compilation logs name the fit
    exported = export.export(jax.jit(flat))(*leaves)
    return exported, out_tree[0], bool(lapack)


def _write_record(path: Path, exported: Any, out_tree: Any, lapack: bool) -> bool:
    """Write a stored program's record to ``path`` atomically (a temporary file renamed);
    ``False`` where it cannot be serialised or the folder cannot be written (the process keeps
    the program all the same)."""
    tmp = path.with_name(f"{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        record = {"exported": bytes(exported.serialize()), "out_tree": out_tree, "lapack": lapack}
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_bytes(pickle.dumps(record))
        os.replace(tmp, path)
    except Exception:  # noqa: BLE001 - a read-only folder, a full disk, a tree pickle refuses
        tmp.unlink(missing_ok=True)
        return False
    return True


def _run_stored(program: _StoredProgram, leaves: list) -> Any:
    """Execute a stored program (one at a time, to the end, where its LAPACK calls need it)."""
    if program.lapack and lapack_serialised():
        with _LAPACK_EXECUTION:
            out = jax.block_until_ready(program.call(*leaves))
    else:
        out = program.call(*leaves)
    return jax.tree_util.tree_unflatten(program.out_tree, out)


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


def jit(fun: Callable | None = None, *, inline_when_traced: bool = False, store_key: str | None = None,
        opt_level: int | None = None, **jit_kwargs: Any) -> Callable:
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

    ``store_key``: a string that, with the arguments' abstract signature, names the program
    in the store of :func:`enable_compilation_cache` (module docstring): it must determine
    everything ``fun`` closes over. ``None``: never stored. Not with ``jit_kwargs``.

    ``opt_level``: XLA's LLVM optimisation level for this program (:func:`program_options`;
    e.g. :func:`opt_level_for` a call's row count), ``None`` for XLA's default.
    """
    if fun is None:
        return lambda f: jit(f, inline_when_traced=inline_when_traced, store_key=store_key, opt_level=opt_level, **jit_kwargs)
    if store_key is not None and jit_kwargs:
        raise TypeError("jit: store_key takes no jax.jit keyword arguments")
    plain = jax.jit(fun, **jit_kwargs)  # nested calls: traced into the outer program
    state: dict = {}  # "compiled": the jax.jit object; "serial": lapack_serialised() then
    lapack: list = []  # non-empty once a trace of the serialised program met a LAPACK call
    traced: list = []  # non-empty after the first call of the serialised program

    @functools.wraps(fun)
    def call(*args: Any, **kwargs: Any) -> Any:
        if any(isinstance(a, jax.core.Tracer) for a in jax.tree_util.tree_leaves((args, kwargs))):
            return fun(*args, **kwargs) if inline_when_traced else plain(*args, **kwargs)
        if store_key is not None:
            leaves, tree = jax.tree_util.tree_flatten(_canonical((args, kwargs)))
            program = _stored_program(fun, store_key, tree, leaves, program_options(opt_level))
            if program is not None:
                return _run_stored(program, leaves)
        if not state:
            with _LOCK:
                if not state:
                    opts = dict(program_options(opt_level))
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
