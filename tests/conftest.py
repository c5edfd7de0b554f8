"""Test configuration: float64 everywhere (the bias engine and the GalSim oracle need it)."""

import jax
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture
def key():
    """A fixed PRNG key; tests split it, never reseed by hand."""
    return jax.random.PRNGKey(20161214)
