"""The JAX build this package runs on: known runtime defects that would hang a fit."""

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
