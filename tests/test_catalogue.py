"""The survey catalogue runner: formats, one row per object, typed errors, resume, Dask.

Tiny catalogues of the paper's 10x10 stamps (a ring of |e| = 0.3 at S/N 40, where every fast fit
converges) in chunks of 16, so that every test of this process shares one compilation. Every test
is in one xdist group (one worker: one compilation, one persistent cache for the subprocess and
the Dask workers).
"""

import importlib.util
import json
import os
import pathlib
import signal
import subprocess
import sys
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("pyarrow")
fits = pytest.importorskip("astropy.io.fits")

from numpyro_shapes import catalogue as cat  # noqa: E402
from numpyro_shapes import cli, sims  # noqa: E402
from numpyro_shapes.errors import PSFFitWarning, ShapesShapeError, ShapesValueError  # noqa: E402
from numpyro_shapes.fit import FitStatus  # noqa: E402

N, CHUNK, SNR = 64, 16, 40.0
ROOT = pathlib.Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.xdist_group("catalogue")


def _columns_identical(a, b) -> None:
    """Two tables hold the same columns with the same bits (NaN patterns included)."""
    assert a.column_names == b.column_names
    for name in a.column_names:
        x = a.column(name).to_numpy(zero_copy_only=False)
        y = b.column(name).to_numpy(zero_copy_only=False)
        if x.dtype.kind == "f":
            assert np.array_equal(x.view(np.uint64), y.astype(x.dtype).view(np.uint64)), name
        else:
            assert np.array_equal(x, y), name


@pytest.fixture(scope="module")
def data():
    """64 stamps, noise per object, with one NaN pixel in row 5."""
    e = np.tile(np.asarray(sims.ring(16, 0.3)), (N // 16, 1))
    st = sims.noisy_stamps(jax.random.PRNGKey(7), e, snr=SNR)
    images = np.array(st.image)
    images[5, 4, 4] = np.nan
    return {"images": images, "sigma": np.full(N, float(st.noise_sigma)), "e": e}


@pytest.fixture(scope="module")
def files(tmp_path_factory, data):
    d = tmp_path_factory.mktemp("cat_inputs")
    ids = np.arange(N, dtype=np.int64) * 3 + 100
    meta = fits.BinTableHDU.from_columns([
        fits.Column(name="id", format="K", array=ids),
        fits.Column(name="snr", format="D", array=np.full(N, SNR)),  # collides: copied as meta_snr
        fits.Column(name="field", format="8A", array=np.array([f"f{i % 3}" for i in range(N)])),
    ], name="META")
    fits.HDUList([fits.PrimaryHDU(), fits.ImageHDU(data["images"], name="IMAGES"),
                  fits.ImageHDU(data["sigma"], name="NOISE"), meta]).writeto(d / "stamps.fits")
    # per-pixel weight maps w = 1/sigma^2, with zeros (bad pixels): under row 5's NaN pixel and on row 7's first column
    weight = np.broadcast_to(1.0 / data["sigma"][:, None, None] ** 2, data["images"].shape).copy()
    weight[5, 4, 4] = 0.0
    weight[7, :, 0] = 0.0
    fits.HDUList([fits.PrimaryHDU(data["images"]), fits.ImageHDU(weight, name="WEIGHT")]).writeto(d / "weights.fits")
    np.savez(d / "stamps.npz", images=data["images"], noise_sigma=data["sigma"], e1_true=data["e"][:, 0])
    return {"fits": d / "stamps.fits", "weights": d / "weights.fits", "npz": d / "stamps.npz", "ids": ids, "dir": d}


@pytest.fixture(scope="module")
def xla_cache(tmp_path_factory):
    """A persistent compilation cache shared by the subprocess and Dask workers of this module."""
    return tmp_path_factory.mktemp("cat_xla_cache")


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory, files, xla_cache):
    """``numpyro-shapes fit`` in a subprocess, slowed to 3 s per chunk, SIGKILLed by a watcher
    thread as soon as its first part file exists. Started before the reference run so that
    its compilation overlaps the reference's (it also fills the compilation cache)."""
    d = tmp_path_factory.mktemp("cat_kill")
    out, parts = d / "k.parquet", d / "k.parquet.parts"
    env = dict(os.environ, **{cat.CHUNK_DELAY_ENV: "3"}, PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "numpyro_shapes.cli", "fit", str(files["npz"]), str(out), "--chunk-size", str(CHUNK),
           "--no-progress", "--keep-parts", "--compile-cache", str(xla_cache)]
    proc = subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    state = {"killed": False}

    def watch():
        deadline = time.monotonic() + 600
        while not list(parts.glob("part-*.parquet")):
            if proc.poll() is not None or time.monotonic() > deadline:
                return
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
        state["killed"] = True

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    yield {"proc": proc, "watcher": watcher, "state": state, "out": out, "parts": parts}
    proc.kill()
    proc.wait()


@pytest.fixture(scope="module")
def reference(tmp_path_factory, files, interrupted):
    """The uninterrupted in-process run of the npz input (MAP + MLE), kept as the reference table."""
    out = tmp_path_factory.mktemp("cat_ref") / "ref.parquet"
    summary = cat.run_catalogue(files["npz"], out, chunk_size=CHUNK, progress=False)
    return summary, cat.read_table(out)


# --------------------------------------------------------------------------------------
# formats, rows, flags
# --------------------------------------------------------------------------------------


def test_npz_one_row_per_object_with_named_status(reference, data):
    summary, t = reference
    assert summary.n_objects == N == t.num_rows and summary.n_chunks == N // CHUNK
    assert summary.chunks_computed == N // CHUNK and summary.chunks_reused == 0 and summary.parts is None
    np.testing.assert_array_equal(t.column("row").to_numpy(), np.arange(N))
    np.testing.assert_array_equal(t.column("id").to_numpy(), np.arange(N))  # no id column: the rows
    np.testing.assert_array_equal(t.column("e1_true").to_numpy(), data["e"][:, 0])  # metadata copied
    for est in ("map", "mle"):
        status = t.column(f"{est}_status").to_numpy()
        names = t.column(f"{est}_status_name").to_pylist()
        assert names == [FitStatus(int(s)).name for s in status]
        valid = t.column(f"{est}_valid").to_numpy()
        # the NaN stamp keeps its row, flagged, with no estimate and no correction
        assert names[5] == "NON_FINITE" and not valid[5]
        for col in (f"{est}_e1", f"{est}_e1_corr", f"{est}_e1_bias", f"{est}_log_density"):
            assert np.isnan(t.column(col).to_numpy()[5])
        others = np.delete(np.arange(N), 5)
        assert np.all(status[others] == 0) and np.all(valid[others])
        assert summary.status_counts[est] == {"CONVERGED": N - 1, "MAX_ITERATIONS": 0, "NON_FINITE": 1, "ON_BOUNDARY": 0, "NOT_A_MAXIMUM": 0, "MULTIMODAL": 0, "LOW_INFORMATION": 0}
        # corrected = raw - noise bias (- prior term for the MAP), row by row
        raw, cor, b = (t.column(f"{est}_e1{s}").to_numpy()[others] for s in ("", "_corr", "_bias"))
        prior = t.column("map_e1_bias_prior").to_numpy()[others] if est == "map" else 0.0
        np.testing.assert_allclose(cor, raw - b - prior, rtol=0, atol=1e-14)
        # ring of |e| = 0.3 at S/N 40: every estimate within 5 sigma of its truth
        err = t.column(f"{est}_e1_err").to_numpy()[others]
        assert np.all(np.abs(raw - data["e"][others, 0]) < 5 * err)
    np.testing.assert_allclose(t.column("snr").to_numpy(), SNR, rtol=1e-12)  # sims.snr_for_noise_sigma
    np.testing.assert_allclose(t.column("noise_sigma").to_numpy(), data["sigma"])
    assert "map_e1_bias_prior" in t.column_names and "mle_e1_bias_prior" not in t.column_names


def test_fits_cube_with_noise_and_meta_matches_npz_and_round_trips_to_fits(tmp_path, files, reference):
    out_pq, out_fits = tmp_path / "a.parquet", tmp_path / "a.fits"
    cat.run_catalogue(files["fits"], out_pq, chunk_size=CHUNK, progress=False)
    t = cat.read_table(out_pq)
    ref = reference[1]
    np.testing.assert_array_equal(t.column("id").to_numpy(), files["ids"])  # META id column
    assert t.column("meta_snr").to_pylist() == [SNR] * N and t.column("field").to_pylist()[:4] == ["f0", "f1", "f2", "f0"]
    for col in ("map_e1", "map_e2_corr", "mle_e1_bias", "mle_status", "snr"):  # same pixels, same bits
        assert np.array_equal(t.column(col).to_numpy(), ref.column(col).to_numpy(), equal_nan=col != "mle_status")
    # the same run written as a FITS binary table reads back identical
    cat.run_catalogue(files["fits"], out_fits, chunk_size=CHUNK, progress=False)
    _columns_identical(t, cat.read_table(out_fits))
    with fits.open(out_fits) as hdul:
        assert hdul["CATALOGUE"].header["NAXIS2"] == N
        assert json.loads(hdul[0].header["NSCONFIG"])["chunk_size"] == CHUNK


def test_external_parquet_metadata_names_the_rows(tmp_path, files, reference):
    import pyarrow as pa
    import pyarrow.parquet as pq

    meta = tmp_path / "meta.parquet"
    pq.write_table(pa.table({"id": [f"obj{i:03d}" for i in range(N)], "mag": np.linspace(20, 24, N)}), meta, row_group_size=24)
    out = tmp_path / "m.parquet"
    cat.run_catalogue(files["npz"], out, meta=meta, chunk_size=CHUNK, progress=False)
    t = cat.read_table(out)
    assert t.column("id").to_pylist() == [f"obj{i:03d}" for i in range(N)]
    np.testing.assert_array_equal(t.column("mag").to_numpy(), np.linspace(20, 24, N))
    assert "e1_true" not in t.column_names  # the external table replaces the file's own metadata
    assert np.array_equal(t.column("map_e1").to_numpy(), reference[1].column("map_e1").to_numpy(), equal_nan=True)
    pq.write_table(pa.table({"id": np.arange(N - 1)}), tmp_path / "short.parquet")
    with pytest.raises(ShapesShapeError, match="meta .* 63 rows, the stamps 64"):
        cat.read_stamps(files["npz"], meta=tmp_path / "short.parquet")


def test_per_pixel_weight_maps(tmp_path, files, reference):
    out = tmp_path / "w.parquet"
    cat.run_catalogue(files["weights"], out, chunk_size=CHUNK, estimators="mle", progress=False)
    t, ref = cat.read_table(out), reference[1]
    assert t.num_rows == N and "map_e1" not in t.column_names
    ok = np.delete(np.arange(N), [5, 7])
    np.testing.assert_allclose(t.column("mle_e1").to_numpy()[ok], ref.column("mle_e1").to_numpy()[ok], rtol=0, atol=1e-10)
    # zero weights: row 5's NaN pixel does not count (the row is fitted, not NON_FINITE), nor row 7's first column
    status = t.column("mle_status").to_numpy()
    assert status[5] == FitStatus.CONVERGED and status[7] == FitStatus.CONVERGED
    with fits.open(files["weights"]) as h:
        w = np.asarray(h["WEIGHT"].data, dtype=float)
        img = np.asarray(h[0].data, dtype=float)
    from numpyro_shapes import fit_map, galaxy_model

    direct = fit_map(galaxy_model, img[[5, 7]], weight=w[[5, 7]], peak=1.0, method="fast")
    np.testing.assert_allclose(t.column("mle_e1").to_numpy()[[5, 7]], np.asarray(direct.params["e"])[:, 0], rtol=0, atol=1e-8)
    # noise maps: snr is the fitted model's Miller S/N over the map (here the MLE's)
    np.testing.assert_array_equal(t.column("snr").to_numpy(), t.column("mle_snr_model").to_numpy())
    assert np.all(np.abs(t.column("snr").to_numpy()[ok] / SNR - 1) < 0.3)
    np.testing.assert_allclose(t.column("noise_sigma").to_numpy()[ok], reference[1].column("noise_sigma").to_numpy()[ok], rtol=1e-12)


# --------------------------------------------------------------------------------------
# typed errors naming the argument
# --------------------------------------------------------------------------------------


def test_bad_input_raises_typed_errors(tmp_path, data, files):
    img, sig = data["images"], data["sigma"]
    with pytest.raises(ShapesValueError, match="input: no such file"):
        cat.read_stamps(tmp_path / "missing.fits")
    fits.HDUList([fits.PrimaryHDU(img[0]), fits.ImageHDU(sig[:1], name="NOISE")]).writeto(tmp_path / "flat.fits")
    with pytest.raises(ShapesShapeError, match=r"images .* 3-D cube \(n, ny, nx\)"):
        cat.read_stamps(tmp_path / "flat.fits")
    fits.HDUList([fits.PrimaryHDU(img)]).writeto(tmp_path / "nonoise.fits")
    with pytest.raises(ShapesValueError, match="NOISE .* or WEIGHT"):
        cat.read_stamps(tmp_path / "nonoise.fits")
    np.savez(tmp_path / "shape.npz", images=img, noise_sigma=sig[:-1])
    with pytest.raises(ShapesShapeError, match=r"noise .*'noise_sigma'.* must be \(\) .*\(64,\)"):
        cat.read_stamps(tmp_path / "shape.npz")
    bad = sig.copy()
    bad[9] = 0.0
    np.savez(tmp_path / "zero.npz", images=img, noise_sigma=bad)
    with pytest.raises(ShapesValueError, match=r"noise .* finite and > 0.*object 9"):
        cat.read_stamps(tmp_path / "zero.npz")
    w = np.ones_like(img)
    w[3, 0, 0] = -1.0
    fits.HDUList([fits.PrimaryHDU(img), fits.ImageHDU(w, name="WEIGHT")]).writeto(tmp_path / "negw.fits")
    with pytest.raises(ShapesValueError, match=r"WEIGHT .* finite and >= 0.*object 3"):
        cat.read_stamps(tmp_path / "negw.fits")
    np.savez(tmp_path / "meta.npz", images=img, noise_sigma=sig, tag=np.zeros((N, 2)))
    with pytest.raises(ShapesShapeError, match="metadata .*'tag'"):
        cat.read_stamps(tmp_path / "meta.npz")
    with pytest.raises(ShapesValueError, match="unknown format"):
        cat.read_stamps(files["dir"] / "stamps.npz", meta=files["npz"])
    if importlib.util.find_spec("zarr") is None:
        (tmp_path / "s.zarr").mkdir()
        with pytest.raises(ShapesValueError, match="zarr store, but the 'zarr' package is not installed"):
            cat.read_stamps(tmp_path / "s.zarr")
    with pytest.raises(ShapesValueError, match="output .* .parquet or .fits"):
        cat.run_catalogue(files["npz"], tmp_path / "x.csv")
    for kw, msg in ((dict(chunk_size=0), "chunk_size"), (dict(estimators="map,bayes"), "estimators"),
                    (dict(free="size"), "free must contain 'e'"), (dict(sigma_e=-1), "sigma_e"),
                    (dict(peak=1.0, flux=2.0), "at most one of peak"), (dict(method="slow"), "method")):
        with pytest.raises(ShapesValueError, match=msg):
            cat.run_catalogue(files["npz"], tmp_path / "x.parquet", **kw)


def test_existing_output_is_not_replaced_without_overwrite(tmp_path, files):
    out = tmp_path / "t.parquet"
    out.write_bytes(b"not ours")
    with pytest.raises(ShapesValueError, match="exists; pass overwrite=True"):
        cat.run_catalogue(files["npz"], out, chunk_size=CHUNK, progress=False)
    assert out.read_bytes() == b"not ours"
    assert cli.main(["fit", str(files["npz"]), str(out), "--no-progress"]) == 2  # the CLI reports it


# --------------------------------------------------------------------------------------
# kill and resume
# --------------------------------------------------------------------------------------


def test_killed_run_resumes_without_redoing_chunks(files, reference, interrupted):
    proc, out, parts = interrupted["proc"], interrupted["out"], interrupted["parts"]
    interrupted["watcher"].join(timeout=600)
    proc.wait(timeout=60)
    assert interrupted["state"]["killed"], proc.stdout.read().decode()
    done = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in parts.glob("part-*.parquet")}
    assert 1 <= len(done) < N // CHUNK and not out.exists()

    # a restart with another configuration is refused, naming what differs
    with pytest.raises(ShapesValueError, match=r"refusing to resume.*sigma_e: 0.3 -> 0.2"):
        cat.run_catalogue(files["npz"], out, chunk_size=CHUNK, sigma_e=0.2, progress=False)
    # the restart (same command) computes only the missing chunks
    assert cli.main(["fit", str(files["npz"]), str(out), "--chunk-size", str(CHUNK), "--no-progress", "--keep-parts"]) == 0
    after = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in parts.glob("part-*.parquet")}
    assert len(after) == N // CHUNK and all(after[k] == v for k, v in done.items())
    log = [json.loads(line) for line in (parts / "log.jsonl").read_text().splitlines()]
    first = {int(k[5:13]) for k in done}
    redone = [r["chunk"] for r in log if r["pid"] == os.getpid()]
    assert sorted(redone) == sorted(set(range(N // CHUNK)) - first)
    t = cat.read_table(out)
    assert sorted(t.column("row").to_pylist()) == list(range(N))  # no duplicated, no missing rows
    _columns_identical(t, reference[1])  # = the uninterrupted run, bit for bit
    assert out.read_bytes() == reference[0].output.read_bytes()  # the very same file


# --------------------------------------------------------------------------------------
# Dask
# --------------------------------------------------------------------------------------


def test_local_cluster_gives_the_in_process_table_bit_for_bit(tmp_path, files, reference, xla_cache):
    distributed = pytest.importorskip("distributed")
    out = tmp_path / "d.parquet"
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as lc, \
            distributed.Client(lc) as client:
        summary = cat.run_catalogue(files["npz"], out, chunk_size=CHUNK, scheduler=client, progress=False,
                                    compile_cache=xla_cache, keep_parts=True)
    assert summary.chunks_computed == N // CHUNK
    pids = {json.loads(line)["pid"] for line in (summary.parts / "log.jsonl").read_text().splitlines()}
    assert os.getpid() not in pids
    _columns_identical(cat.read_table(out), reference[1])
    assert out.read_bytes() == reference[0].output.read_bytes()


def test_psf_image_as_its_own_pixels(tmp_path, capsys):
    """``psf_model="pixel"``: the input's PSF image (a star at half the stamps' pixel) is the
    model's PSF itself (``pixel_psf.PixelPSF``, by FFT), recorded in the manifest as its image
    and ``oversample``. Noise-free stamps rendered through that star come back to the truth (the
    CLI's ``--psf-model pixel --psf-oversample 2`` gives the same table). Bad options are named."""
    import pyarrow.parquet as pq

    from numpyro_shapes.pixel_psf import pixel_psf, pixel_psf_image
    from numpyro_shapes.profiles import profile_mixture
    from numpyro_shapes.psf import moffat_psf, psf_image

    star = np.asarray(psf_image(moffat_psf(3.5, 2.0, n_components=3), shape=(42, 42), pixel_scale=0.5))
    model_psf = pixel_psf(star, 2)
    e = np.array([[0.2, 0.1], [-0.3, 0.05], [0.0, -0.25]])
    clean = np.stack([np.asarray(pixel_psf_image(jnp.asarray(ei), 1.5, 2.0, profile_mixture("exp"), model_psf, shape=(16, 16)))
                      for ei in e])
    sigma = np.sqrt(np.sum(clean**2, axis=(1, 2))) / 40.0
    np.savez(tmp_path / "stamps.npz", images=clean, noise_sigma=sigma, psf=star)
    kw = dict(estimators="mle", profile="exp", size=1.5, flux=2.0, chunk_size=4, progress=False)
    summary = cat.run_catalogue(tmp_path / "stamps.npz", tmp_path / "t.parquet", psf_model="pixel", psf_oversample=2,
                                keep_parts=True, **kw)
    assert summary.psf_residual is None
    manifest = json.loads((tmp_path / "t.parquet.parts" / "manifest.json").read_text())
    assert manifest["config"]["psf"]["oversample"] == 2 and np.shape(manifest["config"]["psf"]["image"]) == (42, 42)
    t = cat.read_table(tmp_path / "t.parquet")
    assert np.all(t.column("mle_status_name").to_numpy(zero_copy_only=False) == "CONVERGED")
    e_fit = np.stack([t.column("mle_e1").to_numpy(), t.column("mle_e2").to_numpy()], axis=1)
    np.testing.assert_allclose(e_fit, e, rtol=0, atol=1e-6)
    args = ["fit", str(tmp_path / "stamps.npz"), str(tmp_path / "c.parquet"), "--estimators", "mle", "--profile", "exp",
            "--size", "1.5", "--flux", "2", "--chunk-size", "4", "--psf-model", "pixel", "--psf-oversample", "2", "--no-progress"]
    assert cli.main(args) == 0
    assert "its own pixels" in capsys.readouterr().out
    np.testing.assert_array_equal(pq.read_table(tmp_path / "c.parquet").column("mle_e1").to_numpy(), t.column("mle_e1").to_numpy())

    # psf_oversample with the mixture: the star is fitted at its own pixel scale, 1/q
    mix, residual = cat.run._fit_file_psf(cat.read_stamps(tmp_path / "stamps.npz"), 3, "mixture", 2)
    true = moffat_psf(3.5, 2.0, n_components=3)
    assert residual < 1e-6
    np.testing.assert_allclose(np.einsum("j,jab->ab", np.asarray(mix.amplitudes), np.asarray(mix.covariances)),
                               np.einsum("j,jab->ab", np.asarray(true.amplitudes), np.asarray(true.covariances)), rtol=1e-5, atol=1e-8)

    np.savez(tmp_path / "no_psf.npz", images=clean, noise_sigma=sigma)
    for path, bad, msg in (("stamps.npz", dict(psf_model="moffat"), "psf_model must be one of"),
                           ("stamps.npz", dict(psf_model="pixel", psf_oversample=0), "psf_oversample"),
                           ("stamps.npz", dict(psf_model="pixel", psf_components=3), "psf_components applies to"),
                           ("no_psf.npz", dict(psf_model="pixel"), "has none")):
        with pytest.raises(ShapesValueError, match=msg):
            cat.run_catalogue(tmp_path / path, tmp_path / "x.parquet", **{**kw, **bad})


# --------------------------------------------------------------------------------------
# the example
# --------------------------------------------------------------------------------------


def test_fit_survey_example(tmp_path):
    spec = importlib.util.spec_from_file_location("fit_survey", ROOT / "examples" / "fit_survey.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = mod.main(n=32, workdir=str(tmp_path), chunk_size=CHUNK)
    assert out["summary"].n_objects == 32 == out["table"].num_rows
    np.testing.assert_array_equal(out["table"].column("id").to_numpy(), np.arange(32) + 10_000)
    for est in ("map", "mle"):
        assert out[est]["n_valid"] == 32
        # ring of 32 orientations: the mean of e1 is 0 up to noise (sd of the mean ~ 0.01)
        assert abs(out[est]["mean_e1_corr"]) < 0.05


def test_psf_image_in_the_input_is_fitted_and_used(tmp_path):
    """``examples/survey_with_psf.py`` noise-free: an npz with one PSF image (``psf``) and
    exponential galaxies through that PSF. The catalogue fits the image by ``fit_psf_image``,
    records the mixture and its residual in the manifest and the summary, and the MLE of
    ``profile="exp"`` through it is the truth (to 1e-5: noise-free, only the right profile and
    PSF give it). The S/N column is the configured exponential's norm through the PSF over
    sigma. Bad PSF inputs are typed errors."""
    from numpyro_shapes.profiles import mixture_image, profile_mixture
    from numpyro_shapes.psf import moffat_psf

    spec = importlib.util.spec_from_file_location("survey_with_psf", ROOT / "examples" / "survey_with_psf.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = mod.main(n=4, snr=None, workdir=str(tmp_path), chunk_size=4)
    src = cat.read_stamps(tmp_path / "stamps.npz")
    assert src.psf_shape == (21, 21) and src.meta_columns == ("e1_true", "e2_true")
    summary = out["summary"]
    assert summary.psf_residual is not None and summary.psf_residual < 1e-6  # the star is a 3-Gaussian mixture
    manifest = json.loads((out["parts"] / "manifest.json").read_text())
    assert manifest["config"]["profile"] == "exp" and len(manifest["config"]["psf"]["amplitudes"]) == 3
    t = out["table"]
    assert np.all(t.column("mle_status_name").to_numpy(zero_copy_only=False) == "CONVERGED")
    np.testing.assert_allclose(out["e_fit"], out["e_true"], rtol=0, atol=1e-5)
    psf = moffat_psf(3.5, 2.0, n_components=3)
    ref = float(np.sqrt(np.sum(np.asarray(mixture_image(jnp.array([0.3, 0.0]), mod.HLR, mod.FLUX, profile_mixture("exp"),
                                                        shape=mod.SHAPE, psf=psf)) ** 2)))
    np.testing.assert_allclose(t.column("snr").to_numpy(), ref / out["sigma"], rtol=1e-6)

    d = np.load(tmp_path / "stamps.npz")
    images, sigma, star = d["images"], d["noise_sigma"], d["psf"]
    kw = dict(estimators="mle", size=mod.HLR, flux=mod.FLUX, profile="exp", chunk_size=4, progress=False)
    np.savez(tmp_path / "nan.npz", images=images, noise_sigma=sigma, psf=np.where(np.arange(21) == 10, np.nan, star))
    with pytest.raises(ShapesValueError, match="the PSF image of .*nan.npz"):
        cat.run_catalogue(tmp_path / "nan.npz", tmp_path / "x.parquet", **kw)
    np.savez(tmp_path / "per_object.npz", images=images, noise_sigma=sigma, psf=np.stack([star] * (len(images) + 1)))
    with pytest.raises(ShapesShapeError, match="one PSF image per object needs shape"):
        cat.read_stamps(tmp_path / "per_object.npz")
    np.savez(tmp_path / "tiny.npz", images=images, noise_sigma=sigma, psf=star[:2, :2])
    with pytest.raises(ShapesShapeError, match=r"psf .* at least 3 x 3"):
        cat.read_stamps(tmp_path / "tiny.npz")
    for bad, msg in ((dict(profile="disc"), "profile must be one of"), (dict(sersic_n=2.0), "sersic_n applies to"),
                     (dict(profile="sersic"), "sersic_n"), (dict(psf=psf, psf_sigma=0.5), "at most one of psf"),
                     (dict(psf_sigma=0.0), "psf_sigma")):
        with pytest.raises(ShapesValueError, match=msg):
            cat.run_catalogue(tmp_path / "stamps.npz", tmp_path / "x.parquet", **{**kw, **bad})


def test_one_star_per_object(tmp_path):
    """An input with one PSF image per object, ``psf`` of shape (n, py, px): with
    ``psf_model="pixel"`` each object is fitted through its own star (fit_map with
    ``psf=per_galaxy(stars)``, row for row), a star that is not usable (NaN) flags only its
    object, and a star count that is not the object count is refused by name. With
    ``psf_model="mixture"`` (the default) each star is fitted by a mixture
    (``chunk._objects_mixtures``: here one Gaussian, which the stars are) and each object is
    fitted through its own, row for row the fit_map through those mixtures; the mixtures are the
    stars' own Gaussians, their residuals are a column, and the NaN star again flags only its
    object."""
    import pyarrow.parquet as pq

    from numpyro_shapes import fit_map, galaxy_model, per_galaxy
    from numpyro_shapes.pixel_psf import pixel_psf, pixel_psf_image
    from numpyro_shapes.profiles import PSFMixture, profile_mixture
    from numpyro_shapes.psf import psf_image

    e = np.array([[0.2, 0.1], [-0.3, 0.05], [0.0, -0.25], [0.1, 0.2], [-0.15, -0.1]])
    covs = [w**2 * np.array([[1.0 + a, b], [b, 1.0 - a]]) for w, a, b in ((0.9, 0.0, 0.0), (1.2, 0.05, -0.02), (1.0, -0.04, 0.03),
                                                                       (1.4, 0.02, 0.05), (0.8, 0.0, -0.04))]
    stars = np.stack([np.asarray(psf_image(PSFMixture(jnp.ones(1), jnp.asarray(c)[None]), shape=(21, 21))) for c in covs])
    clean = np.stack([np.asarray(pixel_psf_image(jnp.asarray(ei), 1.5, 2.0, profile_mixture("exp"), pixel_psf(s), shape=(16, 16)))
                      for ei, s in zip(e, stars)])
    sigma = np.full(len(e), 2e-3)
    images = clean + sigma[:, None, None] * np.random.default_rng(3).standard_normal(clean.shape)
    bad = stars.copy()
    bad[3, 10, 10] = np.nan
    np.savez(tmp_path / "stamps.npz", images=images, noise_sigma=sigma, psf=bad)
    src = cat.read_stamps(tmp_path / "stamps.npz")
    assert src.per_object_psf and src.read_psf(1, 3).shape == (2, 21, 21)
    kw = dict(estimators="mle", profile="exp", size=1.5, flux=2.0, chunk_size=4, progress=False)
    cat.run_catalogue(tmp_path / "stamps.npz", tmp_path / "t.parquet", psf_model="pixel", keep_parts=True, **kw)
    manifest = json.loads((tmp_path / "t.parquet.parts" / "manifest.json").read_text())
    assert manifest["config"]["psf"] == {"per_object": True, "oversample": 1}
    t = pq.read_table(tmp_path / "t.parquet")
    names = list(t.column("mle_status_name").to_numpy(zero_copy_only=False))
    assert names[3] == "NON_FINITE" and not t.column("mle_valid").to_numpy()[3]
    assert [n for i, n in enumerate(names) if i != 3] == ["CONVERGED"] * 4
    e_fit = np.stack([t.column("mle_e1").to_numpy(), t.column("mle_e2").to_numpy()], axis=1)
    ok = np.arange(len(e)) != 3
    direct = fit_map(galaxy_model, images[ok], noise_sigma=sigma[ok], psf=per_galaxy([pixel_psf(s) for s in stars[ok]]),
                        profile="exp", size=1.5, flux=2.0)
    np.testing.assert_allclose(e_fit[ok], np.asarray(direct.params["e"]), rtol=0, atol=1e-9)
    np.testing.assert_allclose(t.column("snr").to_numpy()[ok], np.asarray(direct.s2n), rtol=1e-9)
    # the mixture route: one Gaussian fitted to each star
    cat.run_catalogue(tmp_path / "stamps.npz", tmp_path / "m.parquet", psf_components=1, keep_parts=True, **kw)
    manifest = json.loads((tmp_path / "m.parquet.parts" / "manifest.json").read_text())
    assert manifest["config"]["psf"] == {"per_object": True, "oversample": 1, "model": "mixture", "components": 1}
    m = pq.read_table(tmp_path / "m.parquet")
    assert m.column_names[:5] == ["row", "id", "snr", "noise_sigma", "psf_residual"]
    names = list(m.column("mle_status_name").to_numpy(zero_copy_only=False))
    assert names[3] == "NON_FINITE" and [n for i, n in enumerate(names) if i != 3] == ["CONVERGED"] * 4
    res = m.column("psf_residual").to_numpy()
    assert np.isnan(res[3]) and np.all(res[ok] < 1e-6)
    assert list(m.column("psf_ok").to_numpy()) == [True, True, True, False, True]
    # a star that one Gaussian cannot follow (a core and a halo) is flagged, not silently used
    poor = bad.copy()
    poor[2] = 0.5 * stars[2] + 0.5 * np.asarray(psf_image(PSFMixture(jnp.ones(1), 9.0 * jnp.asarray(covs[2])[None]), shape=(21, 21)))
    np.savez(tmp_path / "poor.npz", images=images, noise_sigma=sigma, psf=poor)
    with pytest.warns(PSFFitWarning, match="1 of 4 stars"):
        cat.run_catalogue(tmp_path / "poor.npz", tmp_path / "p.parquet", psf_components=1, **kw)
    p = pq.read_table(tmp_path / "p.parquet")
    assert p.column("psf_residual").to_numpy()[2] > 1e-2 and not p.column("psf_ok").to_numpy()[2]
    assert p.column("mle_status_name").to_numpy(zero_copy_only=False)[2] == "CONVERGED"
    assert list(p.column("mle_valid").to_numpy()) == [True, True, False, False, True]
    from numpyro_shapes.catalogue import chunk as chunk_mod

    config = cat.make_config(estimators="mle", profile="exp", size=1.5, flux=2.0,
                             psf={"per_object": True, "oversample": 1, "model": "mixture", "components": 1})
    own, usable, _ = chunk_mod._objects_mixtures(config, stars[ok], np.ones(4, bool))
    assert usable.all() and isinstance(own["quad_order"], int)
    np.testing.assert_allclose(np.asarray(own["psf"].value.covariances)[:, 0], np.stack(covs)[ok], rtol=1e-6, atol=1e-8)
    direct = fit_map(galaxy_model, images[ok], noise_sigma=sigma[ok], profile="exp", size=1.5, flux=2.0, **own)
    e_mix = np.stack([m.column("mle_e1").to_numpy(), m.column("mle_e2").to_numpy()], axis=1)
    np.testing.assert_allclose(e_mix[ok], np.asarray(direct.params["e"]), rtol=0, atol=1e-9)
    # the same stars as pixels (by FFT, as the stamps were drawn) or as analytic mixtures: the
    # two renders differ slightly, and the modes by a small fraction of their standard error
    sd = np.stack([m.column("mle_e1_err").to_numpy(), m.column("mle_e2_err").to_numpy()], axis=1)
    assert np.all(np.abs(e_mix[ok] - e_fit[ok]) < 0.2 * sd[ok])
    np.savez(tmp_path / "short.npz", images=images, noise_sigma=sigma, psf=stars[:3])
    with pytest.raises(ShapesShapeError, match=r"one PSF image per object needs shape \(5, py, px\)"):
        cat.read_stamps(tmp_path / "short.npz")


@pytest.mark.parametrize("psf, match", [
    ({"per_object": True, "oversample": 1, "model": "fft"}, "model must be 'pixel' or 'mixture'"),
    ({"per_object": True, "oversample": 1, "model": "mixture", "components": 0}, "components must be an integer >= 1"),
    ({"per_object": True, "oversample": 1, "model": "mixture", "components": 2.5}, "components must be an integer >= 1"),
    ({"per_object": True, "oversample": 0, "model": "mixture"}, "oversample must be an integer >= 1"),
])
def test_bad_per_object_psf_settings_are_typed_errors(psf, match):
    """A per-object PSF's marker names a known model, whole positive component counts and
    oversampling; anything else is a typed error naming the field."""
    with pytest.raises(ShapesValueError, match=match):
        cat.make_config(estimators="mle", profile="exp", size=1.5, flux=2.0, psf=psf)
