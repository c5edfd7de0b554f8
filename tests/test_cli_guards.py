"""Issue 32: the command line refuses unusable outputs at once, with exit status 2 and one line.

* ``numpyro-shapes fit``: two runs on one OUTPUT raced over its part files (the second advised
  deleting a part the first had written correctly). A run now holds ``OUTPUT.lock``; a second
  run is refused before it writes or removes anything, and a lock left by a killed run blocks
  nothing. The catalogue is the paper's 10x10 stamps in one chunk of 16, as in
  ``test_catalogue.py`` (same xdist group: the same compiled fits).
* ``numpyro-shapes reproduce --out``: a folder that cannot be created or written is a typed
  error naming ``--out``, before any stage computes.
"""

import os
import pathlib
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from numpyro_shapes import cli, sims
from numpyro_shapes.errors import ShapesValueError

N, CHUNK, SNR = 16, 16, 40.0


@pytest.fixture(scope="module")
def stamps(tmp_path_factory):
    """16 stamps (a ring of |e| = 0.3 at S/N 40) in an ``.npz`` file."""
    e = np.asarray(sims.ring(16, 0.3))
    st = sims.noisy_stamps(jax.random.PRNGKey(7), e, snr=SNR)
    path = tmp_path_factory.mktemp("guard_inputs") / "stamps.npz"
    np.savez(path, images=np.array(st.image), noise_sigma=np.full(N, float(st.noise_sigma)))
    return path


def _snapshot(folder: pathlib.Path) -> dict:
    return {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(folder.iterdir())}


_HOLDER = """
import fcntl, json, os, socket, sys
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT, 0o644)
fcntl.flock(fd, fcntl.LOCK_EX)
os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname()}).encode())
print("locked", flush=True)
sys.stdin.read()
"""


@pytest.mark.xdist_group("catalogue")
def test_second_fit_on_one_output_is_refused_and_a_dead_holder_blocks_nothing(tmp_path, stamps, monkeypatch, capsys):
    pytest.importorskip("pyarrow")
    pytest.importorskip("fcntl")  # the holder below locks as the runner does on POSIX
    from numpyro_shapes import catalogue as cat

    out = tmp_path / "t.parquet"
    lock, parts = out.with_name("t.parquet.lock"), out.with_name("t.parquet.parts")
    # the first run: another process holding the output's lock, its part folder half written
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(lock)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        parts.mkdir()
        (parts / "manifest.json").write_text("{}")
        (parts / "part-00000000.parquet").write_bytes(b"the first run's part")
        before = _snapshot(parts)
        monkeypatch.setattr(cat.run, "_run_part", lambda task: pytest.fail("the second run computed a chunk"))

        t0 = time.perf_counter()
        with pytest.raises(ShapesValueError, match=rf"output .*t\.parquet.* is in use: another catalogue run \(pid {holder.pid} "):
            cat.run_catalogue(stamps, out, chunk_size=CHUNK, progress=False)
        # the command line, even with --overwrite (which would remove the first run's parts)
        assert cli.main(["fit", str(stamps), str(out), "--chunk-size", str(CHUNK), "--overwrite", "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("numpyro-shapes fit: error: output ") and f"pid {holder.pid}" in err and "Traceback" not in err
        assert time.perf_counter() - t0 < 10
        assert _snapshot(parts) == before and not out.exists()  # nothing written, nothing removed
    finally:
        holder.kill()  # SIGKILL: its lock file stays behind, its lock goes with the process
        holder.wait()
    monkeypatch.undo()

    assert lock.exists()
    for p in parts.iterdir():
        p.unlink()
    parts.rmdir()
    summary = cat.run_catalogue(stamps, out, chunk_size=CHUNK, progress=False)
    assert summary.n_objects == N and cat.read_table(out).num_rows == N
    assert not lock.exists()  # released (and removed) when the run ends


def test_the_lock_is_released_when_a_run_fails(tmp_path, stamps, monkeypatch):
    from numpyro_shapes import catalogue as cat
    from numpyro_shapes.catalogue import run as run_mod

    out = tmp_path / "f.parquet"

    def boom(task):
        raise RuntimeError("chunk failed")

    monkeypatch.setattr(run_mod, "_run_part", boom)
    with pytest.raises(RuntimeError, match="chunk failed"):
        cat.run_catalogue(stamps, out, chunk_size=CHUNK, progress=False)
    assert not out.with_name("f.parquet.lock").exists()
    with run_mod._output_lock(out):  # free again; and held, it refuses another run of this process
        with pytest.raises(ShapesValueError, match=rf"is in use: another catalogue run \(pid {os.getpid()} "):
            cat.run_catalogue(stamps, out, chunk_size=CHUNK, progress=False)


def test_fit_output_under_a_regular_file_is_a_typed_error(tmp_path, stamps, capsys):
    pytest.importorskip("pyarrow")
    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    for out, why in ((afile / "t.parquet", f"'{afile}' is a file"), (afile / "sub" / "t.parquet", "Not a directory")):
        assert cli.main(["fit", str(stamps), str(out), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"numpyro-shapes fit: error: output '{out}': cannot create its folder ({why})") and "Traceback" not in err


def _no_stage(monkeypatch):
    from numpyro_shapes.reproduce import runner

    monkeypatch.setattr(runner, "_module", lambda name: pytest.fail(f"stage {name} ran"))


def test_reproduce_out_under_a_regular_file_exits_2_naming_out(tmp_path, monkeypatch, capsys):
    _no_stage(monkeypatch)
    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    t0 = time.perf_counter()
    assert cli.main(["reproduce", "--tiny", "--out", str(afile / "sub"), "--no-progress", "--no-compile-cache"]) == 2
    assert time.perf_counter() - t0 < 10
    err = capsys.readouterr().err
    assert err.startswith("numpyro-shapes reproduce: error: out: cannot create the output folder")
    assert str(afile / "sub") in err and "(--out)" in err and "Traceback" not in err and err.count("\n") == 1


def test_reproduce_out_that_cannot_be_written_exits_2_before_any_stage(tmp_path, monkeypatch, capsys):
    """A folder that refuses writes (read-only disk, no permission): the write check's own
    temporary file is refused (faked here, so that the test runs as root too, which may write
    in read-only folders), and the command exits 2 naming --out before any stage runs."""
    import tempfile

    _no_stage(monkeypatch)
    real = tempfile.TemporaryFile

    def refused(*args, dir=None, **kwargs):
        if dir is not None and pathlib.Path(dir).name == "cache":
            raise PermissionError(13, "Permission denied")
        return real(*args, dir=dir, **kwargs)

    monkeypatch.setattr(tempfile, "TemporaryFile", refused)
    out = tmp_path / "ro"
    assert cli.main(["reproduce", "--tiny", "--out", str(out), "--no-progress", "--no-compile-cache"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("numpyro-shapes reproduce: error: out: cannot write in the output folder") and "(--out)" in err
    assert "Permission denied" in err and str(out / "cache") in err
