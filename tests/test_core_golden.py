"""The simulator core against recorded rollouts (``tests/data/golden_core.npz``).

The rollouts were recorded with ``tests/data/make_golden.py`` (see there for the cases and what
is stored); this re-runs them and checks that every step's fields agree to 1e-9 and the alarms
exactly, so that an optimisation of ``sim.step`` or of the modules it calls changes nothing.
"""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).with_name("data")


def _load_generator():
    spec = importlib.util.spec_from_file_location("make_golden", DATA / "make_golden.py")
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
    for field in golden.FIELDS:
        want = recorded[f"{name}/{field}"]
        assert got[field].shape == want.shape, field
        bad = np.flatnonzero(~(np.abs(got[field] - want) <= 1e-9).all(axis=1))
        assert bad.size == 0, (
            f"{field} differs from step {bad[0] + 1} on: max |fingerprint change| "
            f"{np.abs(got[field] - want).max():.3g}")
    np.testing.assert_array_equal(got["alarms"], recorded[f"{name}/alarms"])
    for field in golden.FIELDS:
        if f"{name}/last_{field}" not in recorded:  # the big batches keep fingerprints only
            assert f"last_{field}" not in got
            continue
        # rtol only matters for the 1e12 ... 1e20 entries of the ``extreme`` cases
        np.testing.assert_allclose(got[f"last_{field}"], recorded[f"{name}/last_{field}"],
                                   rtol=1e-12, atol=1e-9, err_msg=field)
