"""Test configuration: float64 everywhere (the bias engine and the GalSim oracle need it)."""

import jax
import pytest

jax.config.update("jax_enable_x64", True)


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
