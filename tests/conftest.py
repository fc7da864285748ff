"""Shared fixtures. float64 everywhere: identification and finite differences need it."""

from pathlib import Path

import jax
import numpy as np
import pytest

from kneeid.batch import use_cpu_cores  # noqa: E402

jax.config.update("jax_enable_x64", True)
# The CPU backend as the entry points set it up, with two host devices as the CLI uses on this
# 2-core machine (one per core): the fits' and simulations' batches then run split across
# devices (kneeid.batch.over_devices), and while loops are compiled whole.
use_cpu_cores(2)

REAL_DATA = Path(__file__).resolve().parents[2] / "shared" / "real-data" / "zillen-seal-friction"


@pytest.fixture(scope="session")
def circuit():
    from kneeid import thesis_circuit

    return thesis_circuit()


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def central_difference(f, x, h):
    """(f(x + h) - f(x - h)) / 2h for scalar h."""
    return (f(x + h) - f(x - h)) / (2.0 * h)
