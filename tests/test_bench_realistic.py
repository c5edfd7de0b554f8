"""``benchmarks/bench_realistic.py`` at a tiny size (slow: two 6-free exp ⊗ Moffat compilations).

Noise-free GalSim stamps: the 6-free MLE through the 5-Gaussian mixture fitted to the star
responds to the shear with |m - m_ref| below the issue's 5e-4 goal (the model bias; in units of
its own error it is not zero, ~1.2e-4), and through a 3-Gaussian mixture it does not (the PSF
mixture sets the model bias, ``docs/realistic.md``).
"""

import importlib.util
import json
import pathlib

import numpy as np
import pytest

pytest.importorskip("galsim")

BENCH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "bench_realistic.py"


def _bench():
    spec = importlib.util.spec_from_file_location("bench_realistic", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_noise_free_model_bias_is_set_by_the_psf_mixture(tmp_path):
    bench = _bench()
    out = tmp_path / "realistic.json"
    rec = bench.main(["--n-groups", "4", "--snr", "", "--out", str(out)])
    assert json.loads(out.read_text())["results"].keys() == {"noise-free"}
    row = rec["results"]["noise-free"]["MLE raw"]
    assert row["n_failed"] == 0 and row["n_used"] == 8
    for k in ("dm1", "dm2"):
        assert abs(row[k]) + 3 * row[k + "_err"] < 5e-4, row
    for k in ("c1", "c2"):
        assert abs(row[k]) < 5 * row[k + "_err"] + 1e-6, row
    assert set(rec["results"]["noise-free"]) >= {"hsm REGAUSS", "hsm KSB", "MAP raw"}
    coarse = bench.main(["--n-groups", "4", "--snr", "", "--psf-components", "3"])["results"]["noise-free"]["MLE raw"]
    assert min(coarse["dm1"], coarse["dm2"]) > 5e-4 + 3 * max(coarse["dm1_err"], coarse["dm2_err"]), coarse
    assert np.isfinite(rec["ratio_to_regauss"].get("MLE", np.nan))
