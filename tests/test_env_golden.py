"""The env layer against recorded rollouts (``tests/data/golden_env.npz``).

The rollouts were recorded with ``tests/data/make_golden_env.py`` from the env layer as it was
before its compiled kernels (whole-batch numpy; see there for the cases); this re-runs them and
checks observations, rewards and reward terms to 1e-9 and the episode ends exactly, so that an
optimisation of the env layer changes nothing. (They agreed bit for bit when the kernels came.)
"""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).with_name("data")


def _load_generator():
    spec = importlib.util.spec_from_file_location("make_golden_env", DATA / "make_golden_env.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


golden = _load_generator()


@pytest.fixture(scope="module")
def recorded():
    with np.load(golden.PATH) as data:
        return {key: data[key] for key in data.files}


@pytest.mark.parametrize("name", list(golden.CASES))
def test_rollout_matches_the_recording(recorded, name):
    got = golden.run_case(golden.CASES[name])
    for field in ("obs", "reward", "terms"):
        want = recorded[f"{name}/{field}"]
        assert got[field].shape == want.shape, field
        np.testing.assert_allclose(got[field], want, rtol=1e-12, atol=1e-9, equal_nan=True,
                                   err_msg=f"{name}: {field}")
    np.testing.assert_array_equal(got["done"], recorded[f"{name}/done"])
