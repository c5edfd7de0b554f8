"""Chunked execution of a compiled fit: fixed chunk lengths (few compilations for any catalogue
size), chunks dispatched from a few Python threads so that the CPU cores work in parallel, and
the bookkeeping of which compiled runners are already warm."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._xla import SMALL_CALL_ROWS
from ..errors import ShapesValueError

#: Environment variable that sets the number of threads chunks are dispatched from.
THREADS_ENV = "NUMPYRO_SHAPES_THREADS"

#: The most threads :func:`default_threads` picks by itself (more only through the variable).
MAX_DEFAULT_THREADS = 4


def default_threads() -> int:
    """Threads that :func:`map_chunks` (and so :func:`~numpyro_shapes.fit.fit_map`, the bias
    terms and :func:`~numpyro_shapes.posterior.sample`) dispatch chunks from.

    XLA's CPU backend runs one elementwise kernel on about one core, so compiled chunks executed
    from several Python threads at once are what keeps several cores busy; each thread holds one
    chunk, so the threads also bound the peak memory. ``NUMPYRO_SHAPES_THREADS`` (a positive
    integer) sets the number; unset or empty, it is the number of cores this process may run on,
    at least 1 and at most :data:`MAX_DEFAULT_THREADS` (2 on a 2-core machine; more threads than
    that are unmeasured, see ``docs/performance.md``). Read at every call.

    Raises:
        ShapesValueError: ``NUMPYRO_SHAPES_THREADS`` is set to anything but a positive integer.
    """
    raw = os.environ.get(THREADS_ENV, "").strip()
    if raw:
        try:
            n = int(raw)
        except ValueError:
            n = 0
        if n < 1:
            raise ShapesValueError(f"{THREADS_ENV} must be a positive integer (threads to run chunks from), got {raw!r}")
        return n
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(cores, MAX_DEFAULT_THREADS))


#: ``free parameters x pixels x galaxies`` per compiled chunk of :func:`auto_batch_size`.
_AUTO_BATCH_BUDGET = 102_400


def auto_batch_size(n_free: int, n_pixels: int) -> int:
    r"""The default chunk length of :func:`~numpyro_shapes.fit.fit_map`: the largest power of two
    with $k\,N_\mathrm{pix}\,B \le 102400$ ($k$ free parameters, $N_\mathrm{pix}$ pixels per
    stamp), between :data:`MIN_CHUNK` and 512.

    The fit's largest arrays, the second derivatives of the mean, hold $k^2 N_\mathrm{pix}$
    numbers per galaxy; a chunk is fastest when they stay in cache. The budget is the one
    measured best on the paper's 10 x 10 stamps (512 for 2 free parameters, 128 for 6;
    ``docs/performance.md``, ``docs/api/fit.md``)."""
    b = _AUTO_BATCH_BUDGET // max(int(n_free) * int(n_pixels), 1)
    return int(min(512, max(MIN_CHUNK, 1 << max(int(b), 1).bit_length() - 1)))


#: Chunk length of the second pass of ``method="fast"`` (the quick pass's unconverged rows).
_REFIT_CHUNK = 256

#: Chunk length of ``method="fast"``'s robust fallback (the few rows the fast passes leave
#: unconverged): one fixed length, so the robust program compiles once whatever their count,
#: and short, because the robust path is much slower than the fast one and a chunk runs in full.
_FALLBACK_CHUNK = 8

#: Smallest compiled chunk: fewer stamps are padded up to it, so small calls (a handful of
#: fallback refits, a short S/N point) share one compilation instead of compiling per size.
MIN_CHUNK = 32


def chunk_size(n: int, batch_size: int) -> int:
    """Compiled chunk length for ``n`` rows, at most ``batch_size``: :data:`MIN_CHUNK` for a
    small call (up to ``numpyro_shapes._xla.SMALL_CALL_ROWS`` rows, the calls compiled at XLA's
    level 0), else ``n`` rounded up to a power of two. A model configuration then compiles one
    program for every small call (several chunks of one length, through :func:`map_chunks`'
    threads), where 32, 64 and 128 rows would each compile their own; above it only
    ``log2(batch_size / SMALL_CALL_ROWS)`` more lengths occur, so varying ``n`` does not
    recompile for every new size."""
    b = max(int(batch_size), 1)
    if int(n) <= SMALL_CALL_ROWS:
        return min(b, MIN_CHUNK)
    return min(b, 1 << max(int(n) - 1, 0).bit_length())


def _chunk_length(n: int, batch_size: int, exact: bool) -> int:
    """The compiled chunk length :func:`map_chunks` uses for ``n`` rows."""
    return max(int(batch_size), 1) if exact else chunk_size(max(int(n), 1), batch_size)


def map_chunks(run: Callable, arrays: tuple, batch_size: int, *, threads: int | None = None, exact: bool = False,
               first_alone: bool = True):
    """``run(*chunk)`` over fixed-length chunks of the leading axis of ``arrays``, concatenated.

    The last (or only) chunk is padded by repeating its last row and the padding is dropped from
    the output, so every call reuses one compilation per :func:`chunk_size`. With more than one
    chunk they are dispatched from ``threads`` threads (default :func:`default_threads`) so the
    CPU cores work in parallel (XLA's CPU backend keeps one elementwise kernel on about one
    core); peak memory stays bounded by ``threads`` chunks, whatever the catalogue size.
    ``exact=True`` uses ``batch_size`` itself as the chunk length (one compilation for every
    call, however few rows). ``first_alone=False`` (for a ``run`` already compiled for this chunk
    shape: no tracing left to do) sends the first chunk to the threads with the rest.
    """
    threads = default_threads() if threads is None else int(threads)
    n = arrays[0].shape[0]
    if n == 0:  # nothing to chunk: vmap handles the empty batch
        return run(*arrays)
    bs = _chunk_length(n, batch_size, exact)

    # Slicing and padding are done in NumPy, and NumPy arrays reach the device by ``device_put``:
    # eager jnp slices, concatenations and ``jnp.asarray`` (jax >= 0.10 stages a NumPy array
    # through a compiled identity) would compile a small program for every new shape.
    arrays = tuple(np.asarray(a) for a in arrays)

    def pad(a, m):
        return a if m == bs else np.concatenate([a, np.broadcast_to(a[-1:], (bs - m,) + a.shape[1:])])

    def chunk(start):
        parts = [a[start : start + bs] for a in arrays]
        m = parts[0].shape[0]
        out = jax.block_until_ready(run(*(jax.device_put(pad(a, m)) for a in parts)))
        return jax.tree_util.tree_map(lambda a: np.asarray(a)[:m], out)

    starts = list(range(0, n, bs))
    # The first chunk runs alone: it traces and compiles ``run``. NumPyro's effect-handler
    # stack is one global per process, so two threads tracing a model at once corrupt each
    # other; every later chunk has the same shape and only executes the compiled program.
    chunks = [chunk(starts[0])] if first_alone or len(starts) == 1 or threads <= 1 else []
    rest = starts[len(chunks):]
    if rest and threads > 1:
        with ThreadPoolExecutor(max_workers=threads) as pool:
            chunks += list(pool.map(chunk, rest))
    else:
        chunks += [chunk(s) for s in rest]
    return jax.tree_util.tree_map(lambda *a: jax.device_put(np.concatenate(a)), *chunks)


def _rows(tree, rows: np.ndarray):
    """Every leaf of ``tree`` at ``rows`` (indices or a mask), as host arrays: the gather that
    :func:`_set_rows` scatters back (NumPy, for the same reason)."""
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[rows], tree)


def _set_rows(out, rows: np.ndarray, new):
    """Every leaf of ``out`` with ``leaf[rows]`` replaced by ``new``'s, as host arrays.

    A NumPy scatter: ``out.at[rows].set(new)`` on JAX arrays would compile a program for each
    new ``rows.size`` (the refit passes return a different count of rows at every call)."""

    def put(a, b):
        a = np.array(a)  # a writable host copy
        a[rows] = np.asarray(b)
        return a

    return jax.tree_util.tree_map(put, out, new)


class Runner(NamedTuple):
    """A compiled fit of a chunk, ``run(images, sig)``: ``program(images, sig, traced)`` with the
    Distribution arguments ``traced`` passed as pytrees, and the cache ``key`` of ``program``
    (:func:`_run_chunks` marks ``(key, chunk shape)`` warm once traced). A fast pass also has
    its ``plan`` (:class:`~numpyro_shapes.fit.fast.FastPlan`, passed unbatched) and takes one
    row argument, the ``(n, k)`` starts, zeros where the plan gives none."""

    key: tuple
    program: Callable
    traced: dict
    plan: tuple | None = None
    per_rows: tuple = ()  # per-galaxy model arguments' leaves (galaxy axis first): chunked with the images

    def __call__(self, images, sig, *rows):
        if self.plan is None:
            return self.program(images, sig, self.traced, *rows)
        return self.program(images, sig, self.traced, self.plan, *rows)


#: Runner calls already traced and compiled: (runner key, chunk length, argument shapes).
_WARM: set = set()


def _run_chunks(run: Runner, images, sig, per_gal: bool, batch_size: int, exact: bool = False, rows: tuple = ()):
    """Apply a compiled runner chunk by chunk (see :func:`map_chunks`); a shared ``sig`` is closed
    over; ``rows``: further per-galaxy arrays (e.g. given starts), chunked with the images, and
    after them the runner's own per-galaxy model arguments (:attr:`Runner.per_rows`).

    The first call of a runner for a chunk shape runs its first chunk alone (it traces the
    model); later calls start every chunk on the threads at once, so a catalogue of a few
    chunks keeps the cores busy from the start."""
    n = images.shape[0]
    bs = _chunk_length(n, batch_size, exact)
    rows = tuple(rows) + tuple(run.per_rows)  # the program takes them after the given rows
    dists = jax.tree_util.tree_map(lambda a: (jnp.shape(a), str(jnp.result_type(a))), run.traced)
    warm = (run.key, bs, images.shape[1:], str(images.dtype), jnp.shape(sig), per_gal, str(jax.tree_util.tree_structure(run.traced)),
            tuple(jax.tree_util.tree_leaves(dists)), tuple(np.shape(a)[1:] for a in rows))
    first_alone = warm not in _WARM
    if per_gal:
        out = map_chunks(run, (images, sig, *rows), batch_size, exact=exact, first_alone=first_alone)
    else:
        out = map_chunks(lambda img, *r: run(img, sig, *r), (images, *rows), batch_size, exact=exact, first_alone=first_alone)
    if n:
        _WARM.add(warm)
    return out

