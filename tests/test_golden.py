"""The simulator core and the env layer against recorded rollouts (``tests/data/*.npz``).

* core (``golden_core.npz``, recorded with ``tests/data/make_golden.py``, see there for the cases
  and what is stored): every step's fields agree to 1e-9 and the alarms exactly, so that an
  optimisation of ``sim.step`` or of the modules it calls changes nothing.
* env (``golden_env.npz``, recorded with ``tests/data/make_golden_env.py`` from the env layer as
  it was before its compiled kernels, whole-batch numpy): observations, rewards and reward
  terms agree to 1e-9 and the episode ends exactly, so that an optimisation of the env layer
  changes nothing. (They agreed bit for bit when the kernels came.)

The tolerance, 1e-9, is not there for other machines: the measured spread across machines is
zero. Every case passes bit for bit under each OpenBLAS kernel a CPU can run
(``OPENBLAS_CORETYPE``), numpy's baseline SIMD and numba code for a generic x86-64, which
``.ci/run`` checks; nothing on the simulator's path calls BLAS or numpy's SIMD transcendental
or complex functions. A tolerance could not have absorbed them: the hold-predictor cases of
W-MSR and the median turn a change of 1e-12 into O(1) within 150 steps.
"""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).with_name("data")


def _load_generator(name: str):
    spec = importlib.util.spec_from_file_location(name, DATA / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


core = _load_generator("make_golden")
env = _load_generator("make_golden_env")


def _read(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as data:
        return {key: data[key] for key in data.files}


@pytest.fixture(scope="module")
def recorded_core():
    return _read(core.PATH)


@pytest.fixture(scope="module")
def recorded_env():
    return _read(env.PATH)


@pytest.mark.parametrize("name", list(core.CASES))
def test_core_rollout_matches_the_recording(recorded_core, name):
    got = core.run_case(core.CASES[name])
    for field in core.FIELDS:
        want = recorded_core[f"{name}/{field}"]
        assert got[field].shape == want.shape, field
        bad = np.flatnonzero(~(np.abs(got[field] - want) <= 1e-9).all(axis=1))
        assert bad.size == 0, (
            f"{field} differs from step {bad[0] + 1} on: max |fingerprint change| "
            f"{np.abs(got[field] - want).max():.3g}")
    np.testing.assert_array_equal(got["alarms"], recorded_core[f"{name}/alarms"])
    for field in core.FIELDS:
        if f"{name}/last_{field}" not in recorded_core:  # the big batches keep fingerprints only
            assert f"last_{field}" not in got
            continue
        # rtol only matters for the 1e12 ... 1e20 entries of the ``extreme`` cases
        np.testing.assert_allclose(got[f"last_{field}"], recorded_core[f"{name}/last_{field}"],
                                   rtol=1e-12, atol=1e-9, err_msg=field)


@pytest.mark.parametrize("name", list(env.CASES))
def test_env_rollout_matches_the_recording(recorded_env, name):
    got = env.run_case(env.CASES[name])
    for field in ("obs", "reward", "terms"):
        want = recorded_env[f"{name}/{field}"]
        assert got[field].shape == want.shape, field
        np.testing.assert_allclose(got[field], want, rtol=1e-12, atol=1e-9, equal_nan=True,
                                   err_msg=f"{name}: {field}")
    np.testing.assert_array_equal(got["done"], recorded_env[f"{name}/done"])
