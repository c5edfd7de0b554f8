"""Every example runs (at its tiny default size) and produces sensible output."""

import importlib.util
import pathlib

import numpy as np
import pytest

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_quickstart_runs():
    out = _load("quickstart").main()
    assert out["clean"].shape == (10, 10) and out["image"].shape == (10, 10)
    assert np.isfinite(out["log_density_true"])
    # At S/N 20 the truth is far more probable than a round galaxy.
    assert out["log_density_true"] > out["log_density_round"]


def test_fit_catalogue_runs():
    out = _load("fit_catalogue").main(n=4, snr=30.0)
    for key in ("mle", "map"):
        res = out[key]
        assert res.flat.shape == (4, 2)
        assert np.all(np.asarray(res.converged))
        # at S/N 30 every fit lies within 0.3 of the truth (posterior sd ~ 0.05)
        assert np.all(np.abs(np.asarray(res.params["e"]) - np.asarray(out["truth"])) < 0.3)


def test_bias_correction_runs():
    out = _load("bias_correction").main(n=3, snr=30.0)
    cor, t = out["corrected"], out["at_truth"]
    assert cor.estimate.shape == (3, 2) and np.all(np.asarray(cor.valid))
    # the MAP's prior pulls e1 = 0.3 towards 0: the prior term at the truth is negative in e1
    assert float(t.prior[0]) < 0
    np.testing.assert_allclose(cor.estimate, cor.raw - cor.noise - cor.prior, rtol=1e-12)
    # order 2: the estimate is the paper's transform of the raw mode, term by term
    c2 = out["corrected_order2"]
    assert c2.estimate.shape == (3, 1) and np.all(np.asarray(c2.valid))
    assert np.all(np.isfinite(np.asarray(c2.estimate)))
    # nu_min: the second-order term equals the first order below the 10% point
    conv = out["nu_min"]
    assert 0 < float(conv.equal) < float(conv.ten_percent)
    # 2-D order 2 (multivariate): the transform of the raw 2-D modes; prior terms at the truth as for order 1
    c2d, mv = out["corrected_order2_2d"], out["multivariate_at_truth"]
    assert c2d.estimate.shape == (3, 2) and np.all(np.asarray(c2d.valid))
    np.testing.assert_allclose(mv.first_total, t.total, rtol=1e-10, atol=1e-15)
    # one pass (fast fit + its own first-order terms): the same modes and corrections as the robust fit + correct
    ff, fc = out["fast_fit"], out["fast_corrected"]
    assert np.all(np.asarray(fc.valid))
    np.testing.assert_allclose(ff.flat, out["fit"].flat, rtol=0, atol=1e-8)
    np.testing.assert_allclose(fc.estimate, cor.estimate, rtol=0, atol=1e-8)


@pytest.mark.xdist_group("tiny_reproduction")  # one worker builds the session fixture
def test_reproduce_paper_example_reuses_the_cache(tiny_reproduction, capsys):
    rep = _load("reproduce_paper").main("tiny", out=str(tiny_reproduction), show_progress=False)
    assert all(s.cached for s in rep.stages)  # the session's tiny run is reused, nothing recomputed
    printed = capsys.readouterr().out
    assert len(rep.claims) >= 25 and printed.count("ours") == len(rep.claims)


def test_posterior_vs_map_runs():
    out = _load("posterior_vs_map").main(n=4, snr=15.0, num_samples=75)
    t = out["check"].table.set_index("check")
    assert out["nuts"]["posterior"]["e"].shape == (2, 75, 4, 2)
    assert t.loc["mode", "passed"] and t.loc["mode", "value"] < 1e-4  # the MAP is the posterior's mode
    assert np.all(np.isfinite(out["laplace_is"]["diagnostics"]["pareto_k"].values))
