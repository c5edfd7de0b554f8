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
