"""Shared fixtures: packaged scenarios and their power-flow models (built once per session)."""

import warnings

import pytest

from rhpc_env.config import load_config
from rhpc_env.grid.powerflow import build_feeder

warnings.filterwarnings("ignore", message=".*numba.*")

MODES = ["grid_connected", "islanded"]


@pytest.fixture(scope="session", params=MODES)
def scenario(request):
    return load_config(request.param)


@pytest.fixture(scope="session")
def feeders():
    return {mode: build_feeder(load_config(mode)) for mode in MODES}
