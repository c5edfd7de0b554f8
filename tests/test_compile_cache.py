"""The persistent compilation cache: the command line's default (a user cache folder, or
``--compile-cache DIR``, off with ``--no-compile-cache``), and ``enable_compilation_cache`` for
the library, which changes nothing at import."""

import json
import os
import subprocess
import sys
import textwrap

import pytest

import numpyro_shapes as ns
from numpyro_shapes import cli

ENV = "NUMPYRO_SHAPES_COMPILE_CACHE"


def test_default_folder_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv(ENV, str(tmp_path / "c"))
    assert ns.default_cache_dir() == tmp_path / "c"
    for off in ("0", "off", "", " OFF "):
        monkeypatch.setenv(ENV, off)
        assert ns.default_cache_dir() is None
    monkeypatch.delenv(ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert ns.default_cache_dir() == tmp_path / "xdg" / "numpyro_shapes" / "jax"


@pytest.mark.parametrize("command", [["reproduce", "--tiny"], ["fit", "in.npz", "out.parquet"]])
def test_every_subcommand_takes_the_cache_options(command):
    p = cli.build_parser()
    a = p.parse_args(command)
    assert a.compile_cache is None and not a.no_compile_cache
    assert p.parse_args(command[:1] + ["--compile-cache", "/x"] + command[1:]).compile_cache == "/x"
    assert p.parse_args(command[:1] + ["--no-compile-cache"] + command[1:]).no_compile_cache
    with pytest.raises(SystemExit):  # one or the other
        p.parse_args(command[:1] + ["--no-compile-cache", "--compile-cache", "/x"] + command[1:])


def _run(script: str, env: dict) -> dict:
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def _clean_env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in (ENV, "NUMPYRO_SHAPES_TEST_JAX_CACHE_DIR")}
    return {**env, **extra}


def test_command_line_resolution(tmp_path):
    """In a fresh process (nothing compiled, so each case starts from an unset JAX folder):
    ``--no-compile-cache`` sets nothing; ``--compile-cache DIR`` turns the cache on in DIR;
    without either, the variable's folder (none when it says ``0``); a folder the process has
    already configured is kept."""
    script = """
        import json, os, jax
        from numpyro_shapes import cli
        cases = json.loads(os.environ.pop("CASES"))
        out = []
        for preset, env, argv in cases:
            jax.config.update("jax_compilation_cache_dir", preset)
            os.environ.pop("NUMPYRO_SHAPES_COMPILE_CACHE", None)
            os.environ.update(env)
            got = cli.compile_cache(cli.build_parser().parse_args(argv))
            out.append([got, jax.config.jax_compilation_cache_dir])
        print(json.dumps({"out": out}))
    """
    t = {k: str(tmp_path / k) for k in "vabc"}
    r = {k: str((tmp_path / k).resolve()) for k in "vabc"}
    cases = [
        (None, {ENV: t["v"]}, ["reproduce", "--no-compile-cache"]),
        (None, {}, ["reproduce", "--compile-cache", t["a"]]),
        (None, {ENV: t["b"]}, ["fit", "i.npz", "o.parquet"]),
        (None, {ENV: "0"}, ["reproduce"]),
        ("/configured", {ENV: t["c"]}, ["reproduce"]),
    ]
    got = _run(script, _clean_env(CASES=json.dumps(cases)))["out"]
    assert got == [[None, None], [r["a"], r["a"]], [r["b"], r["b"]], [None, None], ["/configured", "/configured"]]
    assert not (tmp_path / "v").exists() and not (tmp_path / "c").exists()


def test_import_changes_nothing_and_a_second_process_loads_the_program(tmp_path):
    """In a fresh process, importing the package leaves JAX's cache folder unset; after
    ``enable_compilation_cache(DIR)`` a compiled program is written to DIR, and a second
    process compiling the same program loads it from there (JAX's cache-hit counter)."""
    script = f"""
        import jax, json
        jax.config.update("jax_enable_x64", True)
        import numpyro_shapes as ns
        assert not jax.config.jax_compilation_cache_dir, jax.config.jax_compilation_cache_dir
        hits = []
        jax.monitoring.register_event_listener(lambda e, **k: hits.append(e) if "cache_hits" in e else None)
        folder = ns.enable_compilation_cache({str(tmp_path / "cache")!r})
        f = ns._xla.jit(lambda x: jax.numpy.sum(jax.numpy.sin(x) ** 2))
        f(jax.numpy.ones(7)).block_until_ready()
        print(json.dumps({{"folder": str(folder), "hits": len(hits)}}))
    """
    runs = [_run(script, _clean_env()) for _ in range(2)]
    assert runs[0]["folder"] == str((tmp_path / "cache").resolve())
    assert any((tmp_path / "cache").iterdir())
    assert runs[0]["hits"] == 0 and runs[1]["hits"] >= 1


def _hash_seeds_with_two_orders() -> tuple[str, str]:
    """Two ``PYTHONHASHSEED`` values under which a set of NumPyro's field names ``{"loc",
    "scale"}`` iterates in different orders (so a Normal flattens its parameters differently)."""
    seen = {}
    for seed in range(64):
        order = subprocess.run([sys.executable, "-c", "print(tuple({'loc', 'scale'}))"], capture_output=True, text=True,
                               env={**os.environ, "PYTHONHASHSEED": str(seed)}, check=True).stdout.strip()
        seen.setdefault(order, str(seed))
        if len(seen) == 2:
            return tuple(seen.values())
    raise AssertionError("no two hash seeds give different set orders")


def test_a_later_process_runs_the_stored_fit_without_tracing_the_model(tmp_path):
    """``enable_compilation_cache`` also keeps the fit's traced program (``jax.export``): a later
    process, whose string hashing (and so NumPyro's order of a Distribution's fields) differs,
    finds it, runs it without tracing the model, and gets the same bits as the first process
    and as a process without the store (the program exported in memory only)."""
    script = f"""
        import hashlib, json, os
        import jax
        jax.config.update("jax_enable_x64", True)
        import jax.numpy as jnp
        import numpy as np
        import numpyro.distributions as dist
        import numpyro_shapes as ns
        from numpyro_shapes import _xla
        traced = []
        jax.monitoring.register_event_duration_secs_listener(
            lambda e, d, **k: traced.append(str(k.get("fun_name"))) if e.endswith("jaxpr_trace_duration") else None)
        ns.enable_compilation_cache({str(tmp_path / "cache")!r})
        flux = float(ns.render.flux_from_peak(jnp.array([0.3, 0.0]), 1.2))
        st = ns.sims.noisy_stamps(jax.random.PRNGKey(0), jnp.tile(jnp.array([0.3, 0.0]), (8, 1)), snr=20.0)
        # a traced prior of two fields (loc, scale), one of one field, and the fast path
        kw = dict(flux=dist.Normal(jnp.asarray(flux), jnp.asarray(0.2 * flux)), prior=ns.EllipticityPrior(0.3), method="fast")

        def fit():
            got = ns.fit_map(ns.galaxy_model, st.image, noise_sigma=st.noise_sigma, **kw)
            assert int(got.converged.sum()) == 8
            return [np.asarray(a) for a in (got.flat, got.hessian, got.status, got.log_density)]

        first = fit()
        out = {{"digest": hashlib.sha256(b"".join(a.tobytes() for a in first)).hexdigest(), "traced": traced.count("fast_fit"),
               "stored": len(_xla._STORE["stored"]), "loaded": len(_xla._STORE["loaded"])}}
        if os.environ.get("ALSO_PLAIN"):
            _xla._STORE["dir"] = None  # the store off, and this process's programs forgotten
            _xla._STORED.clear()
            again = fit()
            out["plain"] = hashlib.sha256(b"".join(a.tobytes() for a in again)).hexdigest()
            out["traced"] = [out["traced"], traced.count("fast_fit")]
        print(json.dumps(out))
    """
    seed_a, seed_b = _hash_seeds_with_two_orders()
    first = _run(script, _clean_env(PYTHONHASHSEED=seed_a, ALSO_PLAIN="1"))
    later = _run(script, _clean_env(PYTHONHASHSEED=seed_b))
    assert first["stored"] == 1 and first["loaded"] == 0 and first["traced"] == [1, 2]
    assert later["loaded"] == 1 and later["stored"] == 0 and later["traced"] == 0
    assert later["digest"] == first["digest"] == first["plain"]
    assert len(list((tmp_path / "cache" / "programs").iterdir())) == 1


def test_only_the_packages_own_functions_name_a_stored_program():
    """A cache key naming a user's function (or any object known by identity) has no stable
    name, so its program is never stored; the package's module-level models have one, and a
    Distribution is named by its fields, whatever order NumPyro flattens them in."""
    import jax.numpy as jnp
    import numpyro.distributions as dist

    from numpyro_shapes.fit.runners import _freeze, _Ref, _stable_key

    def my_model(image=None, noise_sigma=None):
        pass

    assert _stable_key((_Ref(ns.galaxy_model), _freeze({"flux": 2.0}))).startswith("(fn:numpyro_shapes.models.galaxy_model,")
    assert _stable_key((_Ref(my_model), _freeze({}))) is None
    assert _stable_key((_Ref(ns.galaxy_model), _freeze({"f": object()}))) is None
    a = _freeze(dist.Normal(1.0, 2.0))
    assert a == ("dist", "numpyro.distributions.continuous.Normal", (("loc", ("float", 1.0)), ("scale", ("float", 2.0))), a[3])
    assert _stable_key(_freeze(dist.LogNormal(jnp.zeros(()), 0.5))) is not None


def test_canonical_distributions_restore_the_same_distribution():
    import jax
    import jax.numpy as jnp
    import numpyro.distributions as dist

    from numpyro_shapes._xla import _canonical, _restored

    d = {"c": dist.Normal(jnp.zeros(2), jnp.array([2.0, 3.0])).to_event(1), "x": jnp.ones(3)}
    c = _canonical(d)
    assert c["c"].names == ("base_dist",) and c["c"].values[0].names == ("loc", "scale")
    back = _restored(jax.tree_util.tree_unflatten(*reversed(jax.tree_util.tree_flatten(c))))
    assert isinstance(back["c"], dist.Independent) and back["c"].event_shape == (2,)
    assert jnp.array_equal(back["c"].base_dist.scale, jnp.array([2.0, 3.0])) and jnp.array_equal(back["x"], d["x"])


def test_a_stored_record_naming_anything_else_is_not_loaded(tmp_path):
    """A file in the store that names a global other than JAX's pytree reconstruction or a
    class of the package is refused (``None``: the program is traced and written anew)."""
    import pickle

    from numpyro_shapes import _xla

    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    bad = tmp_path / "x.jaxexport"
    bad.write_bytes(pickle.dumps({"exported": b"", "out_tree": Evil(), "lapack": False}))
    assert _xla._load_program(bad) is None
    with pytest.raises(pickle.UnpicklingError, match="posix.system|os.system|nt.system"):
        import io

        _xla._RecordUnpickler(io.BytesIO(bad.read_bytes())).load()
