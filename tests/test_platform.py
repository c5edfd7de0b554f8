"""The JAX build this package runs on: known runtime defects that would hang a fit, and the
XLA:CPU compilation options the package uses for its own programs."""

import subprocess
import sys
import textwrap

REPRO = textwrap.dedent(
    """
    import jax, jax.numpy as jnp
    jax.config.update("jax_enable_x64", True)
    n, k = 1024, 6
    a = jax.random.normal(jax.random.PRNGKey(0), (n, k, k))
    a = a @ jnp.swapaxes(a, -1, -2) + k * jnp.eye(k)

    @jax.jit
    def f(a, b):  # two independent batched LAPACK calls: the thunk executor runs them at once
        return jnp.linalg.eigh(a)[0].sum() + jnp.linalg.solve(b, jnp.ones((n, k, 1))).sum()

    for i in range(100):
        jax.block_until_ready(f(a + i * 1e-9, a))
    print("ok")
    """
)


def test_batched_lapack_calls_do_not_deadlock_the_cpu_runtime():
    """jaxlib 0.10.x deadlocks here on a 2-core machine (each LAPACK call blocks an intra-op pool
    thread waiting for its batch tasks queued on that same pool), and so did ``fit_map`` on a
    6-parameter batch; pyproject.toml excludes those versions. Subprocess with a timeout, so a
    regression fails instead of hanging the suite."""
    env = {"PATH": "", "JAX_PLATFORMS": "cpu"}
    try:
        out = subprocess.run([sys.executable, "-c", REPRO], capture_output=True, text=True, timeout=120, env=env)
    except subprocess.TimeoutExpired:
        import jaxlib

        raise AssertionError(f"batched eigh + solve hung under jaxlib {jaxlib.__version__} (XLA:CPU pool deadlock)")
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


# --------------------------------------------------------------------------------------
# the package's compilation options (numpyro_shapes._xla)
# --------------------------------------------------------------------------------------


def test_cpu_compiler_options_are_used_here_and_dropped_when_unknown(monkeypatch):
    import jax

    from numpyro_shapes import _xla

    assert jax.default_backend() == "cpu"
    assert dict(_xla.compiler_options()) == _xla.CPU_COMPILER_OPTIONS  # this jaxlib accepts them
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
    assert dict(_xla.compiler_options()) == _xla.CPU_COMPILER_OPTIONS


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
