"""The derivative helpers of ``numpyro_shapes._autodiff``: the same values as JAX's own
transformations, from fewer traced equations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.extend import core as jcore

from numpyro_shapes._autodiff import derivatives, pruned, staged, value_grad_hessian


def _n_eqns(jaxpr) -> int:
    """Equations of a jaxpr, counting those of its sub-jaxprs (jit, custom_jvp, scan, ...)."""
    n = 0
    for eqn in jaxpr.eqns:
        n += 1
        for v in eqn.params.values():
            for sub in v if isinstance(v, (tuple, list)) else (v,):
                if isinstance(sub, jcore.ClosedJaxpr):
                    n += _n_eqns(sub.jaxpr)
                elif isinstance(sub, jcore.Jaxpr):
                    n += _n_eqns(sub)
    return n


def vector_fn(x):
    """R^2 -> R^3, with a custom_jvp inside (the renderer's kind of rule)."""
    return jnp.stack([jnp.sin(x[0]) * x[1] ** 3, jnp.exp(x[0] * x[1]), jax.nn.softplus(x[0] - 2 * x[1])])


@pytest.mark.parametrize("order", [0, 1, 2, 4])
def test_derivatives_are_the_nested_jacfwds(order):
    x = jnp.array([0.3, -0.7])
    got = derivatives(vector_fn, x, order)
    assert len(got) == order + 1
    g = vector_fn
    for m in range(order + 1):
        want = g(x)
        assert got[m].shape == (3,) + (2,) * m
        np.testing.assert_allclose(got[m], want, rtol=1e-14, atol=1e-14 * float(jnp.max(jnp.abs(want))))
        g = jax.jacfwd(g)
    # a scalar argument: jacfwd's layout, (P,) for every order
    t = derivatives(lambda s: jnp.array([s**5, jnp.cos(s)]), jnp.asarray(0.4), 4)
    np.testing.assert_allclose([d[0] for d in t], [0.4**5, 5 * 0.4**4, 20 * 0.4**3, 60 * 0.4**2, 120 * 0.4], rtol=1e-14)
    np.testing.assert_allclose(t[4][1], np.cos(0.4), rtol=1e-14)


def test_derivatives_trace_fewer_equations_than_one_nest_per_order():
    x = jnp.array([0.3, -0.7])

    def separate(z):
        out, g = [vector_fn(z)], vector_fn
        for _ in range(4):
            g = jax.jacfwd(g)
            out.append(g(z))
        return out

    ours = _n_eqns(jax.make_jaxpr(lambda z: derivatives(vector_fn, z, 4))(x).jaxpr)
    theirs = _n_eqns(jax.make_jaxpr(separate)(x).jaxpr)
    assert ours < 0.8 * theirs, (ours, theirs)


def test_value_grad_hessian_is_value_grad_and_hessian():
    def f(x):
        return jnp.sum(jnp.sin(x) * x**2) + jnp.prod(x)

    x = jnp.array([0.2, -1.1, 0.7])
    v, g, h = value_grad_hessian(f, x)
    np.testing.assert_allclose(v, f(x), rtol=1e-15)
    np.testing.assert_allclose(g, jax.grad(f)(x), rtol=1e-14)
    np.testing.assert_allclose(h, jax.hessian(f)(x), rtol=1e-14, atol=1e-15)
    # under vmap and jit, as the fitters call it
    xs = jnp.stack([x, 2 * x])
    vs, gs, hs = jax.jit(jax.vmap(lambda z: value_grad_hessian(f, z)))(xs)
    np.testing.assert_allclose(hs[1], jax.hessian(f)(2 * x), rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(vs, jax.vmap(f)(xs), rtol=1e-15)


def test_pruned_drops_what_the_output_does_not_use_and_keeps_values_and_derivatives():
    """A 'log prior' that also computes an expensive unused 'render' (as a model's trace does):
    the pruned function has the prior's equations only, the same value, gradient and Hessian,
    also where it closes over tracers of an enclosing jit/vmap."""
    data = jnp.linspace(0.0, 1.0, 16)

    def with_render(x, d):
        render = jnp.exp(-((d[:, None] - x[None, :]) ** 2)).sum(1)  # unused by the output
        _ = jnp.sum((d - render) ** 2)
        return -0.5 * jnp.sum(x**2) + jnp.sum(jnp.log1p(x**2))

    x = jnp.array([0.4, -0.2])
    f = lambda z: with_render(z, data)  # noqa: E731
    p = pruned(f, x)
    assert _n_eqns(jax.make_jaxpr(p)(x).jaxpr) < _n_eqns(jax.make_jaxpr(f)(x).jaxpr)
    assert "exp" not in str(jax.make_jaxpr(p)(x))
    for a, b in zip(value_grad_hessian(p, x), value_grad_hessian(f, x)):
        np.testing.assert_allclose(a, b, rtol=1e-15)

    @jax.jit
    def inside(xs, ds):  # the closed-over data is a batched tracer of the outer vmap
        return jax.vmap(lambda z, d: value_grad_hessian(pruned(lambda q: with_render(q, d), z), z))(xs, ds)

    xs, ds = jnp.stack([x, -x]), jnp.stack([data, 2 * data])
    for a, b in zip(inside(xs, ds), jax.vmap(lambda z, d: value_grad_hessian(lambda q: with_render(q, d), z))(xs, ds)):
        np.testing.assert_allclose(a, b, rtol=1e-15)


def test_pruned_keeps_effects():
    seen = []

    def f(x):
        jax.debug.callback(lambda v: seen.append(float(v)), x[0])
        _ = jnp.sum(jnp.exp(x))  # unused: dropped
        return jnp.sum(x**2)

    p = pruned(f, jnp.ones(2))
    assert p is not f and "exp" not in str(jax.make_jaxpr(p)(jnp.ones(2)))
    jax.block_until_ready(p(jnp.array([3.0, 1.0])))
    jax.effects_barrier()
    assert seen == [3.0]


def test_staged_runs_the_python_once_and_keeps_values_and_derivatives():
    """``staged(f, x)`` replays f's program under later transformations: f's Python runs once
    (at staging), and values, forward and reverse derivatives and batching equal f's, also when
    f closes over a tracer of an enclosing ``vmap``."""
    calls = []

    def f(x, c=jnp.array([0.3, -1.2, 2.0])):
        calls.append(1)
        return jnp.sin(x * c[: x.shape[0]]) ** 2 + jnp.exp(x[0] * x[-1])

    x = jnp.array([0.4, -0.7, 1.1])
    g = staged(f, x)
    assert len(calls) == 1
    np.testing.assert_array_equal(g(x), f(x))
    np.testing.assert_array_equal(jax.jacfwd(jax.jacfwd(g))(x), jax.jacfwd(jax.jacfwd(f))(x))
    np.testing.assert_array_equal(jax.grad(lambda z: g(z).sum())(x), jax.grad(lambda z: f(z).sum())(x))
    n = len(calls)
    jax.jacfwd(g)(x), jax.vmap(g)(jnp.stack([x, 2 * x]))
    assert len(calls) == n  # only the direct calls of f above ran its Python

    def outer(scale):  # a closure over a batched tracer
        h = staged(lambda z: f(z) * scale, x)
        return jax.jacfwd(h)(x)

    scales = jnp.array([1.0, -2.5])
    np.testing.assert_allclose(jax.vmap(outer)(scales), jax.vmap(lambda s: jax.jacfwd(lambda z: f(z) * s)(x))(scales),
                               rtol=1e-15, atol=0)
