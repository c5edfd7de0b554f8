"""``numpyro-shapes reproduce``: the runner's cache and table, and the whole pipeline at tiny size."""

from __future__ import annotations

import csv
import math
import types

import numpy as np
import pytest

from numpyro_shapes import cli
from numpyro_shapes.reproduce import MODES, Claim, runner
from numpyro_shapes.reproduce._common import format_pm, verdict_from_interval

#: Every figure the paper has that the issue names, as the paper numbers/labels them.
EXPECTED_FIGURES = (
    "fig1_b1np.png", "fig2_b2np.png", "fig3_numinnp.png", "fig4_simbnp.png",
    "fig5_b1p.png", "fig6_b2p.png", "fig7_numinp.png", "fig8_simbp.png",
    "fig_simbnpests.png", "fig_simbpests.png", "fig_1Dm.png", "fig_sim1DMLE.png", "fig_sim1DMAP.png",
    "fig_m11MLE.png", "fig_m11MAP.png",
)


def _fake_stage(calls: list, value: float = 1.0, bad: str | None = None):
    def compute(cfg):
        calls.append(cfg.mode)
        out = {"x": np.arange(3.0) * value, "names": np.array(["a", "b"])}
        if bad == "object":
            out["o"] = np.array([{"k": 1}], dtype=object)
        return out

    def figures(data, outdir):
        p = outdir / "fake.png"
        p.write_bytes(b"png")
        return [p]

    def claims(data):
        v = float(data["x"][1]) if bad != "nan" else math.nan
        return [Claim("fake_one", "§0", "x is one", "1", v, 0.1, format_pm(v, 0.1), verdict_from_interval(v, 0.1, 0.5, 1.5))]

    return types.SimpleNamespace(compute=compute, figures=figures, claims=claims)


def test_runner_caches_stages_and_writes_tables(tmp_path, monkeypatch):
    calls: list = []
    monkeypatch.setattr(runner, "STAGES", {"fake": ("seed",)})
    monkeypatch.setattr(runner, "_module", lambda name: _fake_stage(calls))
    rep = runner.run(tmp_path, "tiny", log=None)
    assert calls == ["tiny"] and not rep.stages[0].cached
    rows = list(csv.DictReader(open(rep.claims_csv)))
    assert [r["key"] for r in rows] == ["fake_one"] and float(rows[0]["value"]) == 1.0
    assert rows[0]["verdict"] == "agrees"
    assert "| 1 | §0 | x is one |" in rep.claims_md.read_text()
    rep2 = runner.run(tmp_path, "tiny", log=None)  # cached: compute not called again
    assert calls == ["tiny"] and rep2.stages[0].cached
    runner.run(tmp_path, "tiny", seed=3, log=None)  # a different seed is a different cache entry
    runner.run(tmp_path, "tiny", force=True, log=None)
    assert calls == ["tiny", "tiny", "tiny"]


@pytest.mark.parametrize("bad, err", [("object", TypeError), ("nan", ValueError)])
def test_runner_rejects_bad_stage_output(tmp_path, monkeypatch, bad, err):
    monkeypatch.setattr(runner, "STAGES", {"fake": ()})
    monkeypatch.setattr(runner, "_module", lambda name: _fake_stage([], bad=bad))
    with pytest.raises(err):
        runner.run(tmp_path, "tiny", log=None)


def test_runner_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="mode"):
        runner.run(tmp_path, "huge", log=None)
    with pytest.raises(ValueError, match="stages"):
        runner.run(tmp_path, "tiny", stages=["nope"], log=None)


def test_unusable_out_is_a_typed_error_and_exit_2(tmp_path, capsys):
    """``--out`` under a regular file: a ShapesValueError naming ``out`` from the runner, and
    exit status 2 with a one-line message (no traceback) from the command line."""
    from numpyro_shapes import cli
    from numpyro_shapes.errors import ShapesValueError

    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(ShapesValueError, match="out"):
        runner.run(blocker / "sub", "tiny", log=None)
    assert cli.main(["reproduce", "--tiny", "--out", str(blocker / "sub"), "--no-progress", "--no-compile-cache"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("numpyro-shapes reproduce: error: out:") and "Traceback" not in err


def test_verdict_rule():
    assert verdict_from_interval(1.0, 0.1, 0.5, 1.5) == "agrees"
    assert verdict_from_interval(3.0, 0.1, 0.5, 1.5) == "disagrees"
    assert verdict_from_interval(1.4, 0.1, 0.5, 1.5) == "inconclusive"
    assert verdict_from_interval(math.nan, 0.1) == "inconclusive"


def test_full_mode_uses_the_papers_sample_sizes():
    full = MODES["full"]
    assert full.ellipticity_per_snr2 == 1000.0
    assert full.n_at(full.ellipticity_per_snr2, 20.0) == 400_000


@pytest.mark.xdist_group("tiny_reproduction")  # one worker builds the session fixture
def test_reproduce_tiny_end_to_end(tiny_reproduction, capsys):
    out = tiny_reproduction
    figs = sorted(p.name for p in (out / "figures").glob("*.png"))
    for name in EXPECTED_FIGURES:
        assert name in figs, f"missing figure {name}"
        assert (out / "figures" / name).stat().st_size > 5_000  # a drawn figure, not an empty file
    rows = list(csv.DictReader(open(out / "claims.csv")))
    stages = {r["key"].split("_")[0] for r in rows}
    assert stages == {"analytic", "ellipticity", "shear1d", "ring"}
    assert len(rows) >= 25
    assert len({r["key"] for r in rows}) == len(rows)
    for r in rows:
        assert math.isfinite(float(r["value"])) and math.isfinite(float(r["error"])), r["key"]
        assert r["verdict"] in ("agrees", "disagrees", "inconclusive")
        assert r["paper"] and r["ours"] and r["ours"] != "nan", r["key"]
    md = (out / "claims.md").read_text()
    assert md.count("\n| ") - 1 == len(rows)  # one Markdown row per claim (plus the header row)
    # a second run reuses every stage from the cache
    capsys.readouterr()
    assert cli.main(["reproduce", "--tiny", "--out", str(out), "--no-progress"]) == 0
    assert capsys.readouterr().out.count("cached") == 4


def test_console_script_is_installed_and_documents_its_options():
    import subprocess
    import sys
    from importlib.metadata import entry_points

    eps = {ep.name: ep.value for ep in entry_points(group="console_scripts")}
    assert eps.get("numpyro-shapes") == "numpyro_shapes.cli:main"
    out = subprocess.run([sys.executable, "-m", "numpyro_shapes.cli", "reproduce", "--help"],
                         capture_output=True, text=True, check=True).stdout
    for opt in ("--quick", "--full", "--tiny", "--out", "--seed", "--stages", "--force"):
        assert opt in out
