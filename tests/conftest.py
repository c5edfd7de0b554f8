"""Test configuration: float64 everywhere (the bias engine and the GalSim oracle need it), and
one persistent XLA compilation cache shared by the pytest-xdist workers of a run.

The cache lives in a temporary folder made by the controller for this run only (removed when
the run ends), so it never carries anything from one run to the next; inside a run a function
compiled by one worker (the same model, shapes and settings) is loaded by the other instead of
being compiled again. ``NUMPYRO_SHAPES_TEST_JAX_CACHE=0`` switches it off.

A slow run (``-m slow``) crashed twice in XLA (2026-12-22: once in ``deserialize_executable``
with this cache on, once in ``backend_compile_and_load`` with it off), 30 minutes into
``test_pixel_coverage_of_nuts_intervals``. The cause was not the cache: NumPyro's ``MCMC.run``
compiled and kept a new sampling loop at every call until the process ran out of memory
mappings; ``hierarchical.shear_posterior`` no longer uses it (``docs/hierarchical.md``).
"""

import os
import shutil
import tempfile
from pathlib import Path

import jax
import pytest

jax.config.update("jax_enable_x64", True)

_CACHE_ENV = "NUMPYRO_SHAPES_TEST_JAX_CACHE_DIR"


def pytest_configure(config):
    if not hasattr(config, "workerinput"):
        _cpu_options_everywhere()
    if not _cache_wanted(config):
        # the command line's default user cache stays out of a test run (and its subprocesses)
        os.environ["NUMPYRO_SHAPES_COMPILE_CACHE"] = "0"
        return
    if not hasattr(config, "workerinput") and _CACHE_ENV not in os.environ:
        # the controller (or a single process): a fresh folder, inherited by the workers it spawns
        path = tempfile.mkdtemp(prefix="numpyro_shapes_jax_cache_")
        os.environ[_CACHE_ENV] = path
        config._numpyro_shapes_cache = path
    path = os.environ.get(_CACHE_ENV)
    if path:
        # the command line run in a subprocess (``numpyro-shapes fit``) shares the run's cache,
        # not the user's cache folder
        os.environ["NUMPYRO_SHAPES_COMPILE_CACHE"] = path
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
        # and the fits' traced programs (numpyro_shapes._xla, "Stored programs"): a program
        # that one worker traced and exported is loaded by the other, not traced again
        from numpyro_shapes import _xla

        _xla._STORE["dir"] = Path(path) / _xla.STORED_PROGRAMS


def _cache_wanted(config) -> bool:
    """The shared compilation cache: on unless ``NUMPYRO_SHAPES_TEST_JAX_CACHE=0``."""
    return os.environ.get("NUMPYRO_SHAPES_TEST_JAX_CACHE", "1") != "0"


#: LLVM optimisation level of the test run's XLA:CPU compilations (``XLA_FLAGS``), unless
#: ``NUMPYRO_SHAPES_TEST_OPT_LEVEL`` says otherwise (e.g. ``3``, XLA's default).
TEST_OPT_LEVEL = os.environ.get("NUMPYRO_SHAPES_TEST_OPT_LEVEL", "0")


def _cpu_options_everywhere() -> None:
    """The package compiles its own programs with ``numpyro_shapes._xla.CPU_COMPILER_OPTIONS``
    (faster to compile and to run here); NumPyro's own jitted functions (``MCMC`` in the
    hierarchical and model tests) get the same options through ``XLA_FLAGS``, set by the
    controller before any worker (or subprocess) starts, only where this jaxlib accepts them.

    The test run also lowers XLA's LLVM backend optimisation level to ``TEST_OPT_LEVEL`` (0):
    most tests fit a few dozen stamps once, so their time is compilation, and a fast-path fit
    program compiles about 2.7x faster at level 0 while running about 3x slower (measured on
    the project's 2-core machine: 4.8 s -> 1.8 s to compile, 0.35 s -> 1.1 s for 2048 stamps).
    The whole default run, same code, one run after the other: 1110 s at XLA's default level
    (3), 817 s at 0.
    XLA compiles without fast-math at every level, so results agree with the default level's to
    rounding (fits of 64 stamps, 2 and 6 free: modes and Hessians within 3e-15 of their largest
    entries), far inside every tolerance here; benchmarks, examples run by hand and users keep
    XLA's default.
    """
    # The optimisation level goes into XLA_FLAGS before anything starts the backend here (the
    # probe below does): XLA reads the flags once, so a single-process run (``-n 0``) compiles
    # at the level of the subprocesses it starts, whose results some tests compare bit for bit.
    flags = os.environ.get("XLA_FLAGS", "")
    if TEST_OPT_LEVEL and "--xla_backend_optimization_level=" not in flags:
        flags = f"{flags} --xla_backend_optimization_level={int(TEST_OPT_LEVEL)}".strip()
        os.environ["XLA_FLAGS"] = flags
    from numpyro_shapes import _xla

    opts = _xla.compiler_options()
    extra = [f"--{k}={str(v).lower()}" for k, v in opts if f"--{k}=" not in flags]
    if extra:
        os.environ["XLA_FLAGS"] = " ".join([flags] + extra).strip()


#: ``NUMPYRO_SHAPES_TEST_COMPILE_PROFILE=<folder>``: each process of the run writes there, per
#: test, the seconds JAX spent tracing, lowering and compiling (``jax.monitoring``'s duration
#: events) beside the test's wall time: where a run's time goes, to decide what to share. With
#: ``NUMPYRO_SHAPES_TEST_COMPILE_PROFILE_NAMES=1`` also each test's compilations and their
#: seconds by program name (``jax_log_compiles`` on for the whole run: a test that asserts no
#: compilation log, ``test_repeated_shear_posterior_compiles_nothing...``, then fails).
_PROFILE_ENV = "NUMPYRO_SHAPES_TEST_COMPILE_PROFILE"
_PROFILE_EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "trace",
                   "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
                   "/jax/core/compile/backend_compile_duration": "compile"}
_profile: dict = {"current": None, "rows": {}}


def _on_duration(event: str, secs: float, **_) -> None:
    name = _PROFILE_EVENTS.get(event)
    if name and _profile["current"] is not None:
        row = _profile["rows"].setdefault(_profile["current"], {"trace": 0.0, "lower": 0.0, "compile": 0.0, "wall": 0.0})
        row[name] += secs
        if name == "compile" and "program" in _profile:  # the _NAMES mode: seconds per program name
            secs_by_name = _profile["name_secs"].setdefault(_profile["current"], {})
            secs_by_name[_profile["program"]] = secs_by_name.get(_profile["program"], 0.0) + secs


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    if not os.environ.get(_PROFILE_ENV):
        yield
        return
    if _profile["current"] is None and not _profile["rows"]:
        jax.monitoring.register_event_duration_secs_listener(_on_duration)
        if os.environ.get(_PROFILE_ENV + "_NAMES"):  # also count compilations by program name
            import logging

            class _Names(logging.Handler):
                def emit(self, record):
                    msg = record.getMessage()
                    if msg.startswith("Compiling ") and _profile["current"] is not None:
                        name = msg.split(" ")[1]
                        names = _profile["names"].setdefault(_profile["current"], {})
                        names[name] = names.get(name, 0) + 1
                        _profile["program"] = name  # the backend compilation that follows is this one's

            _profile["names"], _profile["name_secs"], _profile["program"] = {}, {}, ""
            jax.config.update("jax_log_compiles", True)
            logging.getLogger("jax").addHandler(_Names())
    import time

    _profile["current"] = item.nodeid
    t0 = time.perf_counter()
    yield
    row = _profile["rows"].setdefault(item.nodeid, {"trace": 0.0, "lower": 0.0, "compile": 0.0, "wall": 0.0})
    row["wall"] += time.perf_counter() - t0
    _profile["current"] = None


def _write_profile(config) -> None:
    folder = os.environ.get(_PROFILE_ENV)
    if folder and _profile["rows"]:
        import json

        worker = getattr(config, "workerinput", {}).get("workerid", "main")
        Path(folder).mkdir(parents=True, exist_ok=True)
        (Path(folder) / f"{worker}.json").write_text(json.dumps(_profile["rows"], indent=0))
        if "names" in _profile:
            (Path(folder) / f"{worker}.names.json").write_text(json.dumps(_profile["names"], indent=0))
            (Path(folder) / f"{worker}.name_secs.json").write_text(json.dumps(_profile["name_secs"], indent=0))


def pytest_unconfigure(config):
    _write_profile(config)
    path = getattr(config, "_numpyro_shapes_cache", None)
    if path:
        shutil.rmtree(path, ignore_errors=True)
        os.environ.pop(_CACHE_ENV, None)


#: The smoke run (``-m smoke``: ``.ci/run`` runs it on Python 3.12 with the newest jax and
#: ArviZ 1.x): node-id prefixes of default-run tests covering render (against GalSim, and the
#: renderer's derivative rules in forward and reverse mode), fit (fast and robust, fallback,
#: compilation), the correction, posterior laplace-is and NUTS, hierarchical, the catalogue
#: in process, masks and weight maps, and a PSF per object. Each also runs in the default suite.
SMOKE = (
    "tests/test_platform.py",
    "tests/test_render.py::test_matches_galsim_real_space",
    "tests/test_render.py::test_psf_convolution_matches_galsim_convolve",
    "tests/test_render.py::test_derivative_rule_equals_autodiff_of_the_formula",
    "tests/test_fit.py::test_fast_path_fallback_refits_the_failures_with_the_robust_path",
    "tests/test_fit.py::test_repeated_fast_fits_compile_nothing_whatever_the_count_of_refitted_rows",
    "tests/test_fit.py::test_failing_galaxy_is_flagged_not_propagated",
    "tests/test_bias.py::test_correct_on_fits_and_monte_carlo_bias_removal",
    "tests/test_bias.py::test_six_parameter_terms_and_errors",
    "tests/test_posterior.py::test_linear_gaussian_posterior_matches_closed_form",
    "tests/test_posterior.py::test_datatree_output_for_arviz_1",
    "tests/test_hierarchical.py::test_nuts_and_laplace_match_the_exact_posterior",
    "tests/test_hierarchical.py::test_datatree_output_for_arviz_1",
    "tests/test_hierarchical.py::test_example_runs",
    "tests/test_catalogue.py::test_npz_one_row_per_object_with_named_status",
    "tests/test_catalogue.py::test_killed_run_resumes_without_redoing_chunks",
    "tests/test_inputs.py::test_masked_array_and_weight_map_are_the_explicit_mask",
    "tests/test_inputs.py::test_a_stamp_without_information_about_e_is_flagged",
    "tests/test_psf.py::test_fit_recovers_a_sum_of_elliptical_gaussians",
    "tests/test_psf.py::test_galaxy_model_with_a_psf_mixture_is_mixture_image",
    "tests/test_pixel_psf.py::test_oversampled_gaussian_star_is_the_exact_pixel_integral",
    "tests/test_pixel_psf.py::test_derivatives_match_finite_differences",
    "tests/test_per_galaxy.py::test_each_galaxy_is_fitted_and_corrected_through_its_own_star",
)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.nodeid.startswith(SMOKE):
            item.add_marker(pytest.mark.smoke)


@pytest.fixture
def key():
    """A fixed PRNG key; tests split it, never reseed by hand."""
    return jax.random.PRNGKey(20161214)


@pytest.fixture(scope="session")
def tiny_reproduction(tmp_path_factory):
    """``numpyro-shapes reproduce --tiny`` run once per session; returns its output folder."""
    from numpyro_shapes import cli

    out = tmp_path_factory.mktemp("reproduce") / "tiny"
    assert cli.main(["reproduce", "--tiny", "--out", str(out), "--no-progress"]) == 0
    return out


@pytest.fixture
def no_continuation(monkeypatch):
    """The fast path without its continuation pass (``fit.api._continue_unfinished``, the rows
    the full pass leaves at ``MAX_ITERATIONS`` fitted on from their last iterate): for the tests
    of the robust fallback and of the passes before it, whose rows it would otherwise finish."""
    from numpyro_shapes.fit import api

    monkeypatch.setattr(api, "_continue_unfinished", lambda out, rows, *args, **kwargs: (out, rows))


@pytest.fixture
def optimised_xla(monkeypatch):
    """The package's programs compiled at XLA's default LLVM optimisation level (3) in this test,
    not the run's ``TEST_OPT_LEVEL``: for the tests whose time goes into running compiled
    sampling loops (NUTS), which level 0 runs about 3x slower, rather than into compiling them.
    A per-compilation option, fixed at the first call of each ``numpyro_shapes._xla.jit``
    program: a runner first compiled here keeps level 3 in the later tests that reuse it (the
    levels agree to rounding, as ``_cpu_options_everywhere`` says), and the persistent cache
    keys on the options."""
    from numpyro_shapes import _xla

    opts = tuple(sorted({**dict(_xla.compiler_options()), "xla_backend_optimization_level": 3}.items()))
    monkeypatch.setattr(_xla, "compiler_options", lambda: opts)
