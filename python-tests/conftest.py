"""Shared fixtures of the Python test suite."""

import numpy as np
import pytest

import ctbot


@pytest.fixture(scope="session")
def model() -> ctbot.Model:
    return ctbot.Model()


@pytest.fixture()
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def random_configs(model: ctbot.Model, rng: np.random.Generator, n: int) -> np.ndarray:
    lo, hi = model.lower, model.upper
    return lo + rng.random((n, 7)) * (hi - lo)
