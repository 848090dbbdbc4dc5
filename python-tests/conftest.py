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


def coarse_scene_kwargs() -> dict:
    """The collision crate's test settings: organs at 6 mm, skin at 15 mm, field at 10 mm."""
    return dict(resolution=0.006, skin_resolution=0.015, sdf_step=0.01)


@pytest.fixture(scope="session")
def scene() -> ctbot.Scene:
    """A coarse MIRD scene (bore, table, phantom), built once."""
    return ctbot.Scene(**coarse_scene_kwargs())
