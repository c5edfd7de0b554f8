"""Compilation of the package's own programs: ``jax.jit`` with XLA:CPU options chosen by measurement.

XLA:CPU (recent jaxlib versions) emits fused elementwise kernels with its newer "fusion emitters"
by default. For this package's programs (renders of small stamps built from ``erf``/``exp``,
their forward-mode derivatives, batched while loops) the older emitters compile faster and run
faster on CPU. On the project's 2-core machine (jax 0.9.2; both compilations of the same
function in one process, timed alternately) the ``method="fast"`` fit of 1000 paper stamps runs
1.3-1.5x faster and compiles about 1.3x faster, the first-order bias terms run 1.3x faster, and
the results agree to 2e-16 (``docs/api/fit.md`` has the table and the end-to-end numbers).

:func:`jit` is ``jax.jit`` with ``compiler_options=CPU_COMPILER_OPTIONS`` when the default backend
is the CPU and this jaxlib accepts them (probed once by compiling a trivial function; an
unknown option raises there and the options are then dropped, never crashing). The options are
per-compilation, not global: nothing is changed for the user's own ``jax.jit`` functions, and
nothing happens at import (the probe runs at the first call). ``NUMPYRO_SHAPES_CPU_OPTIONS=0``
in the environment compiles with XLA's defaults instead.
"""

from __future__ import annotations

import functools
import os
import threading
from typing import Any, Callable

import jax

#: XLA debug options used for the package's CPU compilations (see the module docstring).
CPU_COMPILER_OPTIONS: dict[str, Any] = {"xla_cpu_use_fusion_emitters": False}

_ENV = "NUMPYRO_SHAPES_CPU_OPTIONS"
_LOCK = threading.Lock()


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


def jit(fun: Callable | None = None, **jit_kwargs: Any) -> Callable:
    """``jax.jit(fun, **jit_kwargs)`` compiled with :func:`compiler_options`.

    Usable as ``jit(f)``, ``jit(f, static_argnames=...)`` or as a decorator
    (``@jit`` / ``@jit(static_argnames=...)``). The ``jax.jit`` object is made at the first call
    (so the backend is not touched at import); calls inside an outer ``jit`` are traced into
    the outer program as usual.
    """
    if fun is None:
        return lambda f: jit(f, **jit_kwargs)
    plain = jax.jit(fun, **jit_kwargs)  # nested calls: traced into the outer program
    box: list = []

    @functools.wraps(fun)
    def call(*args: Any, **kwargs: Any) -> Any:
        if any(isinstance(a, jax.core.Tracer) for a in jax.tree_util.tree_leaves((args, kwargs))):
            return plain(*args, **kwargs)
        if not box:
            with _LOCK:
                if not box:
                    opts = compiler_options()
                    box.append(jax.jit(fun, **jit_kwargs, compiler_options=dict(opts)) if opts else plain)
        try:
            return box[0](*args, **kwargs)
        except ValueError as err:  # called with constants while an outer function is traced
            if box[0] is plain or "compiler_options" not in str(err):
                raise
            return plain(*args, **kwargs)

    return call
