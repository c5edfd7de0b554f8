"""The JAX build this package runs on: known runtime defects that would hang a fit, and the
XLA:CPU compilation options the package uses for its own programs."""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

#: Two independent batched LAPACK calls in one program: XLA:CPU's runtime runs them at once, and
#: jaxlib 0.10.x deadlocks there on a 2-core machine (each call holds an intra-op pool thread
#: while it waits for its batch's tasks, queued on that same pool); then a 6-parameter
#: ``fit_map`` (a vmapped ``eigh`` beside a ``solve``) and its laplace-is posterior, whose two
#: chunks run the same LAPACK-calling program from two threads at once (that hung on 0.10.2 too).
REPRO = textwrap.dedent(
    """
    import jax, jax.numpy as jnp
    jax.config.update("jax_enable_x64", True)
    from numpyro_shapes import _xla
    n, k = 1024, 6
    a = jax.random.normal(jax.random.PRNGKey(0), (n, k, k))
    a = a @ jnp.swapaxes(a, -1, -2) + k * jnp.eye(k)

    @_xla.jit
    def f(a, b):
        return jnp.linalg.eigh(a)[0].sum() + jnp.linalg.solve(b, jnp.ones((n, k, 1))).sum()

    for i in range(100):
        jax.block_until_ready(f(a + i * 1e-9, a))

    import numpyro_shapes as ns
    e = jnp.tile(jnp.array([0.3, 0.0]), (64, 1))
    st = ns.sims.noisy_stamps(jax.random.PRNGKey(1), e, snr=20.0)
    import numpyro.distributions as dist
    flux = ns.render.flux_from_peak(jnp.array([0.3, 0.0]), 1.2, 1.0)
    fit = ns.fit_map(ns.galaxy_model, st.image, noise_sigma=st.noise_sigma, prior=ns.EllipticityPrior(0.3),
                     size=dist.LogNormal(jnp.log(1.2), 0.5), flux=dist.Normal(flux, 10 * flux),
                     centroid=dist.Normal(jnp.zeros(2), 2.0).to_event(1), method="fast", batch_size=32)
    assert fit.flat.shape == (64, 6)
    # two chunks of 32 from two threads: the same LAPACK-calling program executing twice at once
    lis = ns.posterior.sample(ns.galaxy_model, st.image, noise_sigma=st.noise_sigma, method="laplace-is", fit=fit,
                              num_draws=200, prior=ns.EllipticityPrior(0.3), size=dist.LogNormal(jnp.log(1.2), 0.5),
                              flux=dist.Normal(flux, 10 * flux), centroid=dist.Normal(jnp.zeros(2), 2.0).to_event(1))
    print("ok", _xla.lapack_serialised())
    """
)


def _serialised_by_default() -> bool:
    """Whether this jaxlib's CPU default is already the serialised mode (no backend started)."""
    from numpyro_shapes import _xla

    return os.environ.get("NUMPYRO_SHAPES_SERIAL_LAPACK") is None and _xla.deadlocking_jaxlib()


#: "1" (forced on) is a second configuration only where the default is not already it.
SERIAL_MODES = ["default"] if _serialised_by_default() else ["default", "1"]


@pytest.mark.parametrize("serial", SERIAL_MODES)
def test_package_programs_with_batched_lapack_calls_finish(serial):
    """The package's own programs finish on every supported jaxlib: two independent batched
    LAPACK calls compiled by ``_xla.jit``, then a 6-parameter fast fit and laplace-is from two
    threads. On jaxlib 0.10.x plain ``jax.jit`` of the first hangs for ever at 0% CPU, and so
    did the laplace-is chunks; ``_xla.jit`` chains the calls within a program and runs such
    programs one at a time there (``serial="default"``), and ``"1"`` forces both on this jaxlib
    too (run only where it differs from the default). In a subprocess with a timeout, so a
    regression fails instead of hanging the suite."""
    env = {"PATH": "", "JAX_PLATFORMS": "cpu", "XLA_FLAGS": os.environ.get("XLA_FLAGS", "")}
    if serial != "default":
        env["NUMPYRO_SHAPES_SERIAL_LAPACK"] = serial
    try:
        out = subprocess.run([sys.executable, "-c", REPRO], capture_output=True, text=True, timeout=240, env=env)
    except subprocess.TimeoutExpired:
        import jaxlib

        raise AssertionError(f"batched eigh + solve hung under jaxlib {jaxlib.__version__} (XLA:CPU pool deadlock)")
    assert out.returncode == 0 and out.stdout.startswith("ok"), out.stderr[-3000:]
    if serial == "1" or _serialised_by_default():
        assert out.stdout.split()[1] == "True"


def _ancestors(jaxpr) -> dict:
    """``{var: set of equation indices it depends on}`` for one level of ``jaxpr``."""
    from jax.extend.core import Literal

    dep: dict = {}
    for i, eqn in enumerate(jaxpr.eqns):
        up = set().union(*[dep.get(v, set()) for v in eqn.invars if not isinstance(v, Literal)]) | {i}
        for v in eqn.outvars:
            dep[v] = up
    return dep


def _calls(eqn, name: str) -> bool:
    """Whether ``eqn`` is a ``name`` equation or holds one in a nested program."""
    from jax.extend.core import ClosedJaxpr

    if eqn.primitive.name == name:
        return True
    subs = [p for v in eqn.params.values() for p in (v if isinstance(v, tuple) else (v,)) if isinstance(p, ClosedJaxpr)]
    return any(_calls(e, name) for c in subs for e in c.jaxpr.eqns)


def _lapack_then(jaxpr, first: str, second: str) -> bool:
    """Whether the first equation of ``jaxpr`` calling ``second`` depends on the first calling ``first``."""
    from jax.extend.core import Literal

    i = next(n for n, e in enumerate(jaxpr.eqns) if _calls(e, first))
    j = next(n for n, e in enumerate(jaxpr.eqns) if _calls(e, second))
    dep = _ancestors(jaxpr)
    return any(i in dep.get(v, set()) for v in jaxpr.eqns[j].invars if not isinstance(v, Literal))


def test_serialise_lapack_chains_independent_calls_and_keeps_every_bit():
    """``_xla.serialise_lapack`` makes the second of two independent LAPACK calls depend on the
    first (at top level, inside a while loop's body and inside ``custom_linear_solve``'s
    jaxprs), and the program computes the same bits as without it, NaNs and infs included."""
    from numpyro_shapes import _xla

    n, k = 8, 3
    a = jax.random.normal(jax.random.PRNGKey(0), (n, k, k))
    a = a @ jnp.swapaxes(a, -1, -2) + k * jnp.eye(k)
    b = a.at[0, 0, 0].set(jnp.nan).at[1, 1, 1].set(jnp.inf)  # non-finite rows stay as they were

    def f(a, b):
        top = jnp.linalg.eigh(a)[0].sum(-1) + jnp.linalg.solve(b, jnp.ones((n, k, 1)))[..., 0, 0]

        def step(c):
            i, acc = c
            return i + 1, acc + jnp.linalg.eigh(a + i)[0][:, 0] + jnp.linalg.cholesky(a)[:, 0, 0]

        looped = jax.lax.while_loop(lambda c: c[0] < 2, step, (0, jnp.zeros(n)))[1]
        return top, looped

    plain = jax.make_jaxpr(f)(a, a).jaxpr
    chained = jax.make_jaxpr(_xla.serialise_lapack(f))(a, a).jaxpr
    assert not _lapack_then(plain, "eigh", "lu") and _lapack_then(chained, "eigh", "lu")
    body = next(e for e in chained.eqns if e.primitive.name == "while").params["body_jaxpr"].jaxpr
    assert _lapack_then(body, "eigh", "cholesky")
    assert not _lapack_then(next(e for e in plain.eqns if e.primitive.name == "while").params["body_jaxpr"].jaxpr,
                            "eigh", "cholesky")
    # the values: equal bit for bit (the chained program on every jaxlib; the plain one has no
    # two independent batched calls once a's eigenvalues feed b, so it cannot hang)
    g = lambda a, b: f(a, b + 0.0 * jnp.linalg.eigh(a)[0][:, :1, None])  # noqa: E731
    want = jax.jit(g)(a, b)
    got = jax.jit(_xla.serialise_lapack(g))(a, b)
    for w, x in zip(want, got):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(w))
    assert np.isnan(np.asarray(got[0])[0])


# --------------------------------------------------------------------------------------
# the package's compilation options (numpyro_shapes._xla)
# --------------------------------------------------------------------------------------


def test_cpu_compiler_options_are_used_here_and_dropped_when_unknown(monkeypatch):
    import jax

    from numpyro_shapes import _xla

    assert jax.default_backend() == "cpu"
    try:  # does this jaxlib know the options? (newer ones dropped the older fusion emitters)
        jax.jit(lambda x: x * 2, compiler_options=dict(_xla.CPU_COMPILER_OPTIONS)).lower(1.0).compile()
        accepted = True
    except Exception:  # noqa: BLE001
        accepted = False
    assert dict(_xla.compiler_options()) == (_xla.CPU_COMPILER_OPTIONS if accepted else {})
    try:
        monkeypatch.setattr(_xla, "CPU_COMPILER_OPTIONS", {"xla_cpu_no_such_option_here": True})
        _xla.compiler_options.cache_clear()
        assert _xla.compiler_options() == ()  # rejected by XLA at the probe: dropped, no crash
        monkeypatch.setattr(_xla, "CPU_COMPILER_OPTIONS", {"xla_cpu_use_fusion_emitters": False})
        monkeypatch.setenv("NUMPYRO_SHAPES_CPU_OPTIONS", "0")
        _xla.compiler_options.cache_clear()
        assert _xla.compiler_options() == ()  # the opt-out
    finally:
        monkeypatch.undo()
        _xla.compiler_options.cache_clear()
    assert dict(_xla.compiler_options()) == (_xla.CPU_COMPILER_OPTIONS if accepted else {})


def test_package_jit_matches_jax_jit_top_level_and_nested():
    """Same numbers as ``jax.jit`` (to rounding: the options change the generated code, not the
    arithmetic), called at top level, inside an outer ``jax.jit`` with traced arguments, and
    inside one with constant arguments (which must not pass compiler options to a nested jit)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from numpyro_shapes import _xla
    from numpyro_shapes.render import gaussian_image

    def render(e):
        return gaussian_image(e, 1.2, 3.0, shape=(10, 10), quad_order=12)

    ours, theirs = _xla.jit(render), jax.jit(render)
    e = jnp.array([0.3, -0.2])
    np.testing.assert_allclose(ours(e), theirs(e), rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(jax.jit(lambda x: ours(x))(e), theirs(e), rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(jax.jit(lambda x: ours(np.array([0.3, -0.2])) + 0 * x.sum())(e), theirs(e), rtol=1e-13, atol=1e-15)
    jac = jax.jacfwd(ours)(e)  # transformations see through the wrapper
    np.testing.assert_allclose(jac, jax.jacfwd(theirs)(e), rtol=1e-12, atol=1e-14)

    @_xla.jit(static_argnames=("n",))
    def power(x, n):
        return x**n

    assert float(power(2.0, n=3)) == 8.0


def test_lapack_programs_execute_one_at_a_time_where_serialised(monkeypatch):
    """Where the chaining is on, a program that calls LAPACK runs under the process-wide lock
    (two threads' programs cannot hold the pool at once) and one without LAPACK does not, after
    its first (traced) call; where it is off, neither takes the lock."""
    from numpyro_shapes import _xla

    entered = []

    class Recording:
        def __enter__(self):
            entered.append(True)

        def __exit__(self, *exc):
            return False

    def calls():
        entered.clear()
        with_lapack = _xla.jit(lambda a: jnp.linalg.solve(a, jnp.ones((4, 3, 1))))
        without = _xla.jit(lambda a: a * 2.0)
        a = jnp.eye(3)[None].repeat(4, 0) * 2.0
        for _ in range(2):
            np.testing.assert_allclose(with_lapack(a), 0.5 * np.ones((4, 3, 1)))
            without(a)
        return len(entered)

    monkeypatch.setattr(_xla, "_LAPACK_EXECUTION", Recording())
    try:
        for flag, want in (("1", 3), ("0", 0)):  # 1: both calls of with_lapack + the first of without
            monkeypatch.setenv("NUMPYRO_SHAPES_SERIAL_LAPACK", flag)
            _xla.lapack_serialised.cache_clear()
            assert calls() == want, flag
    finally:
        monkeypatch.undo()
        _xla.lapack_serialised.cache_clear()


def test_every_source_file_compiles_without_warnings():
    """No source file of the package, its tests, examples or benchmarks has an invalid escape
    sequence (a DeprecationWarning on Python 3.11, a SyntaxWarning on 3.12, an error to come),
    e.g. a LaTeX ``\\det`` in a docstring that is not raw."""
    import pathlib
    import warnings

    root = pathlib.Path(__file__).resolve().parents[1]
    files = [p for d in ("numpyro_shapes", "tests", "examples", "benchmarks", "tools") for p in (root / d).rglob("*.py")]
    assert len(files) > 50
    bad = []
    for p in files:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            try:
                compile(p.read_text(encoding="utf-8"), str(p), "exec")
            except (SyntaxError, Warning) as err:
                bad.append(f"{p.relative_to(root)}: {err}")
    assert not bad, bad
