"""The fit package: its names, the direction of its imports, the threads setting and the cache keys."""

import ast
import gc
import inspect
import math
import pathlib
import weakref

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import pytest

from numpyro_shapes import fit as fit_mod
from numpyro_shapes.errors import ShapesValueError

#: Every name the single-module ``numpyro_shapes/fit.py`` defined, before it became a package.
OLD_NAMES = (
    "ELLIPTICITY_SITES FitStatus FitSpec MapFit Moments image_moments adaptive_moments moments_ellipticity _latent_sites "
    "_candidates _flat_inverse _Problem _problem _fit_starts _fit_from_start _fit_pick START_GROUP _group_size _robust_batch "
    "_unwrap_normal gaussian_observation _F_SLACK _no_worse _fit_one_fast _status _freeze _RUNNERS _MAX_RUNNERS "
    "_split_distributions _runner _holds_tracer _abstract_sites _spec_of fit_map _fit_with _fit_map _auto_coarse _quick_schedule "
    "_AUTO_BATCH_BUDGET auto_batch_size _REFIT_CHUNK _FALLBACK_CHUNK MIN_CHUNK chunk_size _chunk_length map_chunks _set_rows _WARM "
    "_run_chunks _FIXED_SCALE _check_fixed_scale _fast_path_refusal"
).split()

#: The package's modules in import order: each imports (within the package) only earlier ones.
ORDER = ("contract", "results", "moments", "per_galaxy", "problem", "status", "screen", "robust", "fast", "chunks", "runners", "api")


def test_every_name_of_the_old_module_is_importable_from_the_package():
    missing = [n for n in OLD_NAMES if not hasattr(fit_mod, n)]
    assert not missing
    assert set(fit_mod.__all__) >= {"FitStatus", "FitSpec", "MapFit", "fit_map", "moments_ellipticity", "image_moments",
                                    "adaptive_moments", "Moments", "ELLIPTICITY_SITES", "gaussian_observation", "auto_batch_size"}
    from numpyro_shapes import FitStatus, MapFit, fit_map

    assert (FitStatus, MapFit, fit_map) == (fit_mod.FitStatus, fit_mod.MapFit, fit_mod.fit_map)


def test_the_caches_are_the_objects_the_modules_use():
    """``fit_mod._WARM.clear()`` and ``len(fit_mod._RUNNERS)`` act on the code's own caches."""
    assert fit_mod._WARM is fit_mod.chunks._WARM
    assert fit_mod._RUNNERS is fit_mod.runners._RUNNERS
    assert fit_mod._FIXED_SCALE is fit_mod.runners._FIXED_SCALE
    for name in ("_fit_with", "_freeze", "_split_distributions", "_abstract_sites", "_latent_sites", "_holds_tracer",
                 "_auto_coarse", "_group_size", "map_chunks", "chunk_size"):
        obj = getattr(fit_mod, name)
        assert getattr(inspect.getmodule(obj), name) is obj


def test_imports_inside_the_package_flow_one_way():
    root = pathlib.Path(fit_mod.__file__).parent
    assert sorted(p.stem for p in root.glob("*.py") if p.stem != "__init__") == sorted(ORDER)
    for i, name in enumerate(ORDER):
        tree = ast.parse((root / f"{name}.py").read_text())
        used = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.level == 1 and n.module}
        assert used <= set(ORDER[:i]), (name, used - set(ORDER[:i]))


def test_fit_map_signature_is_unchanged():
    sig = inspect.signature(fit_mod.fit_map)
    expected = [
        ("model", inspect.Parameter.empty), ("images", inspect.Parameter.empty), ("noise_sigma", None), ("mask", None),
        ("weight", None), ("radii", (0.25, 0.5, 0.75, 0.9, 0.97)), ("n_angles", 8), ("n_starts", 3), ("maxiter", 50), ("gtol", 1e-5),
        ("newton_steps", None), ("tol", 1e-16), ("boundary", 1e-3), ("edge_radii", (0.99, 0.995, 0.999)), ("batch_size", "auto"),
        ("key", None), ("nan_policy", "raise"), ("method", "auto"), ("iterations", None), ("exact_steps", 3), ("quick", "auto"),
        ("fallback", True), ("coarse_kwargs", "auto"), ("screen_gap", 5.0), ("model_kwargs", None),
        ("data_arg", "image"), ("noise_arg", "noise_sigma"), ("obs_site", "image"), ("kwargs", inspect.Parameter.empty),
    ]
    assert [(p.name, p.default) for p in sig.parameters.values()] == expected
    assert list(fit_mod.FitOptions._fields) == [n for n, _ in expected[5:-5]]


def test_gaussian_observation_is_named_and_still_unpacks():
    def model(image=None, noise_sigma=1.0):
        x = numpyro.sample("x", dist.Normal(0.0, 1.0))
        numpyro.sample("image", dist.Normal(x, noise_sigma).expand((2, 2)).mask(jnp.eye(2) > 0).to_event(2), obs=image)

    obs = fit_mod.gaussian_observation(model, {"x": jnp.asarray(0.5)}, "image", image=jnp.zeros((2, 2)), noise_sigma=2.0)
    loc, scale, weight, trace = obs
    assert obs.loc is loc and obs.trace is trace and "image" in trace
    np.testing.assert_array_equal(loc, np.full((2, 2), 0.5))
    np.testing.assert_array_equal(scale, np.full((2, 2), 2.0))
    np.testing.assert_array_equal(weight, np.eye(2))


def test_posterior_flat_names_are_the_fit_specs():
    from numpyro_shapes import galaxy_model, posterior

    kw = dict(size=dist.LogNormal(0.0, 0.5), flux=dist.Normal(10.0, 5.0), centroid=dist.Normal(jnp.zeros(2), 1.0).to_event(1))
    flat = posterior._flat_model(galaxy_model, kw, jnp.zeros((6, 6)), 0.1)
    spec = fit_mod._spec_of(galaxy_model, kw, jnp.zeros((6, 6)), 0.1, jax.random.PRNGKey(0))
    assert flat.flat_names == spec.flat_names == ("centroid[0]", "centroid[1]", "e[0]", "e[1]", "flux", "size")


def test_check_order_takes_the_order_only():
    from numpyro_shapes.bias import _check_order

    assert list(inspect.signature(_check_order).parameters) == ["order"]
    _check_order(1), _check_order(2)
    with pytest.raises(ShapesValueError, match="order must be 1 or 2"):
        _check_order(3)


# --------------------------------------------------------------------------------------
# threads
# --------------------------------------------------------------------------------------


def test_default_threads_from_the_cores(monkeypatch):
    import os

    monkeypatch.delenv("NUMPYRO_SHAPES_THREADS", raising=False)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    assert fit_mod.default_threads() == max(1, min(cores, fit_mod.chunks.MAX_DEFAULT_THREADS))
    monkeypatch.setenv("NUMPYRO_SHAPES_THREADS", "")  # empty: unset
    assert fit_mod.default_threads() == max(1, min(cores, fit_mod.chunks.MAX_DEFAULT_THREADS))


@pytest.mark.parametrize("value, expected", [("1", 1), ("3", 3), (" 7 ", 7), ("64", 64)])
def test_default_threads_from_the_environment(monkeypatch, value, expected):
    monkeypatch.setenv("NUMPYRO_SHAPES_THREADS", value)
    assert fit_mod.default_threads() == expected


@pytest.mark.parametrize("value", ["0", "-2", "two", "1.5", "2 threads"])
def test_bad_threads_setting_is_a_clear_error(monkeypatch, value):
    monkeypatch.setenv("NUMPYRO_SHAPES_THREADS", value)
    with pytest.raises(ShapesValueError, match="NUMPYRO_SHAPES_THREADS must be a positive integer"):
        fit_mod.default_threads()
    with pytest.raises(ShapesValueError, match="NUMPYRO_SHAPES_THREADS"):
        fit_mod.map_chunks(lambda a: a, (np.zeros((4, 1)),), 2)


def test_map_chunks_runs_on_the_threads_it_is_given(monkeypatch):
    import threading

    def run(a):
        names.add(threading.current_thread().name)
        return a * 2

    a = np.arange(8.0)[:, None]
    monkeypatch.setenv("NUMPYRO_SHAPES_THREADS", "1")
    names: set = set()
    np.testing.assert_array_equal(fit_mod.map_chunks(run, (a,), 2, first_alone=False), 2 * a)
    assert names == {threading.current_thread().name}  # one thread: every chunk here, in order
    monkeypatch.setenv("NUMPYRO_SHAPES_THREADS", "3")
    names = set()
    np.testing.assert_array_equal(fit_mod.map_chunks(run, (a,), 2, first_alone=False), 2 * a)
    assert threading.current_thread().name not in names  # dispatched to the pool


# --------------------------------------------------------------------------------------
# cache keys
# --------------------------------------------------------------------------------------


def _lognormal_model(mu: float):
    """A model whose mode depends on ``mu`` (a closure: every call makes a new function)."""

    def model(image=None, noise_sigma=1.0):
        numpyro.sample("x", dist.LogNormal(mu, 0.5))
        numpyro.sample("image", dist.Normal(0.0, noise_sigma).expand(jnp.shape(image)).to_event(2), obs=image)

    return model


def test_models_dropped_one_after_another_do_not_share_a_compiled_fit():
    """Closures made in a loop, each fitted and dropped before the next is made: CPython may give
    the next one the dropped one's ``id``, but each gets its own program and its own mode
    (``exp(mu - 1/4)``), because the cache key holds the model, keeping it (and its id) alive."""
    refs = []
    for mu in (0.0, 1.0):
        model = _lognormal_model(mu)
        res = fit_mod.fit_map(model, jnp.zeros((3, 3)), noise_sigma=1.0, n_starts=1)
        np.testing.assert_allclose(res.params["x"][0], math.exp(mu - 0.25), rtol=0, atol=1e-8)
        refs.append(weakref.ref(model))
        del model, res
        gc.collect()
    held = [k[0].obj for k in fit_mod._RUNNERS]
    assert all(r() is not None and any(m is r() for m in held) for r in refs)


def test_identity_keys_hold_their_objects():
    """``_freeze`` of an argument compared by identity (a callable, an arbitrary object) keeps it
    alive, so its ``id`` is never another object's while the key exists; keys compare by
    identity, not by the object's own ``==``."""

    class Same:
        def __eq__(self, other):
            return True

        __hash__ = None  # unhashable, as a dataclass with eq=True is

    def f():
        return 1

    obj = Same()
    keys = (fit_mod._freeze({"fn": f, "obj": obj}),)
    wf, wo = weakref.ref(f), weakref.ref(obj)
    del f, obj
    gc.collect()
    assert wf() is not None and wo() is not None
    hash(keys[0])
    a, b = Same(), Same()
    assert fit_mod._freeze(a) != fit_mod._freeze(b) and fit_mod._freeze(a) == fit_mod._freeze(a)
    # values still key by value: equal arrays and priors share one fingerprint
    assert fit_mod._freeze(np.arange(3.0)) == fit_mod._freeze(np.arange(3.0))
    assert fit_mod._freeze(dist.Normal(0.0, 1.0)) == fit_mod._freeze(dist.Normal(0.0, 1.0))


def test_small_calls_compile_at_level_0_and_large_calls_at_xlas_default(monkeypatch):
    """A call of at most ``SMALL_CALL_ROWS`` galaxies compiles its fit programs at XLA's LLVM
    level 0 (``opt_level`` in the runner's key and in the program's options), a larger call with
    XLA's default (no level of its own); each galaxy's mode is the same in both
    (``test_both_levels_give_the_same_fits`` compares the two levels themselves). A level in
    ``XLA_FLAGS`` (this run's ``TEST_OPT_LEVEL``) is every program's: no call sets its own."""
    import os

    from numpyro_shapes import _xla

    assert "--xla_backend_optimization_level=" in os.environ.get("XLA_FLAGS", "")  # set by conftest
    assert _xla.opt_level_for(1) is None
    flags = " ".join(f for f in os.environ["XLA_FLAGS"].split() if not f.startswith("--xla_backend_optimization_level="))
    monkeypatch.setenv("XLA_FLAGS", flags)  # the process's XLA read its flags at start: only the package's rule changes
    assert _xla.opt_level_for(_xla.SMALL_CALL_ROWS) == 0 and _xla.opt_level_for(_xla.SMALL_CALL_ROWS + 1) is None
    base = dict(_xla.compiler_options())
    assert dict(_xla.program_options(None)) == base
    assert dict(_xla.program_options(0)) == {**base, "xla_backend_optimization_level": 0}  # CPU: this run's backend
    model = _lognormal_model(0.5)
    images = np.zeros((_xla.SMALL_CALL_ROWS + 1, 3, 3))
    small = fit_mod.fit_map(model, images[:4], noise_sigma=1.0, method="fast")
    assert _levels(model) == {0}
    large = fit_mod.fit_map(model, images, noise_sigma=1.0, method="fast")
    assert _levels(model) == {0, None}
    np.testing.assert_allclose(large.flat[:4], small.flat, rtol=1e-13)


def _levels(model) -> set:
    """The ``opt_level`` entries of ``model``'s runner keys (``None``: a key without one)."""
    last = [k[-1] for k in fit_mod._RUNNERS if k[0].obj is model]
    return {v[1] if isinstance(v, tuple) and v[:1] == ("opt_level",) else None for v in last}


BOTH_LEVELS = """
import jax, numpy as np
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpyro_shapes as ns
from numpyro_shapes import _xla
n = _xla.SMALL_CALL_ROWS + 32
e = ns.sims.population(jax.random.PRNGKey(3), n, 0.3)
st = ns.sims.noisy_stamps(jax.random.PRNGKey(4), e, snr=15.0)
flux = float(ns.render.flux_from_peak(jnp.array([0.3, 0.0]), 1.2, 1.0))
kw = dict(noise_sigma=st.noise_sigma, flux=flux, prior=ns.EllipticityPrior(0.3))
large = ns.fit_map(ns.galaxy_model, st.image, **kw)            # XLA's default level
small = ns.fit_map(ns.galaxy_model, st.image[:16], **kw)       # level 0
cl, cs = ns.bias.correct(large, order=2), ns.bias.correct(small, order=2)
same = np.asarray(large.status)[:16] == np.asarray(small.status)
print("ok" if same.all() else "status", float(np.max(np.abs(np.asarray(large.flat)[:16] - np.asarray(small.flat)))),
      float(np.max(np.abs(np.asarray(large.hessian)[:16] - np.asarray(small.hessian)) / np.max(np.abs(np.asarray(small.hessian))))),
      float(np.nanmax(np.abs(np.asarray(cl.estimate)[:16] - np.asarray(cs.estimate)))))
"""


@pytest.mark.slow
def test_both_levels_give_the_same_fits():
    """In a process with XLA's defaults (no ``XLA_FLAGS``): the fits and order-2 corrections of
    16 galaxies in a small call (level 0) equal, to rounding, theirs inside a call of 160 (XLA's
    default level 3): XLA compiles without fast-math at both levels."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, "-c", BOTH_LEVELS], capture_output=True, text=True, timeout=600, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    verdict, d_flat, d_hess, d_est = out.stdout.split()
    assert verdict == "ok"
    assert float(d_flat) < 1e-12 and float(d_hess) < 1e-12 and float(d_est) < 1e-12
