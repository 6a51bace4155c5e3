"""The physics interface (rhpc_env.grid.physics): both models behind one call, one result type."""

import ast
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from rhpc_env import sim
from rhpc_env.config import load_config
from rhpc_env.grid import dynamics, physics
from rhpc_env.grid.dispatch import dispatch, setpoints
from rhpc_env.grid.powerflow import GridResult, PowerFlowResult, build_feeder, solve

GRID = Path(physics.__file__).parent


@pytest.fixture(scope="module", params=["quasi_static", "dynamic"])
def setup(request):
    cfg = load_config("islanded").replace(physics=request.param)
    feeder = build_feeder(cfg)
    plan = dispatch(cfg, feeder)
    loads = (feeder.base_p_load_mw[None].repeat(2, 0), feeder.base_q_load_mvar[None].repeat(2, 0))
    setpoints = (plan.p_dg_mw[None].repeat(2, 0), plan.q_dg_mvar[None].repeat(2, 0))
    return cfg, feeder, physics.make_physics(cfg, feeder), loads, setpoints


def test_both_models_give_one_result_type(setup):
    cfg, feeder, model, loads, setpoints = setup
    assert isinstance(model, physics.Dynamic if cfg.physics == "dynamic" else physics.QuasiStatic)
    assert model.lags_gfl == (cfg.physics == "dynamic")
    start = model.reset(*loads, *setpoints)
    after = model.step(start.state, *(1.05 * a for a in loads), *setpoints)
    for out in (start, after):
        assert type(out.grid) is GridResult and out.grid.converged.all()
        assert out.p_meas.shape == out.q_meas.shape == (2, cfg.n_dg)
        np.testing.assert_array_equal(out.state.v, out.grid.v_complex)
        assert (out.grid.e is None) == (cfg.physics == "quasi_static")
    assert PowerFlowResult is GridResult and dynamics.DynamicsOutput is GridResult


def test_quasi_static_is_the_power_flow(setup):
    cfg, feeder, model, loads, setpoints = setup
    if cfg.physics != "quasi_static":
        pytest.skip("quasi-static only")
    start = model.reset(*loads, *setpoints)
    after = model.step(start.state, *(1.05 * a for a in loads), *setpoints)
    want = solve(feeder, *(1.05 * a for a in loads), *setpoints, start.state.v)
    np.testing.assert_array_equal(after.grid.v_complex, want.v_complex)
    np.testing.assert_array_equal(after.p_meas, want.p_dg_mw)


def test_dynamic_measures_the_filtered_gfm_power(setup):
    cfg, feeder, model, loads, setpoints = setup
    if cfg.physics != "dynamic":
        pytest.skip("dynamic only")
    start = model.reset(*loads, *setpoints)
    after = model.step(start.state, *(1.05 * a for a in loads), *setpoints)
    gfm, gfl = model.model.gfm_dg, model.model.gfl_dg
    np.testing.assert_array_equal(after.p_meas[:, gfm], after.state.p_m_mw)
    np.testing.assert_array_equal(after.p_meas[:, gfl], after.grid.p_dg_mw[:, gfl])
    np.testing.assert_array_equal(start.p_meas[:, gfl], setpoints[0][:, gfl])
    mismatch = (after.grid.p_dg_mw - setpoints[0]).sum(axis=1)
    np.testing.assert_allclose(after.grid.mismatch_p_mw, mismatch, rtol=0, atol=1e-12)


def test_keep_holds_the_failed_rows(setup):
    cfg, feeder, model, loads, setpoints = setup
    start = model.reset(*loads, *setpoints)
    after = model.step(start.state, *(1.05 * a for a in loads), *setpoints)
    ok = np.array([True, False])
    kept = model.keep(ok, after.state, start.state)
    np.testing.assert_array_equal(kept.v[0], after.state.v[0])
    np.testing.assert_array_equal(kept.v[1], start.state.v[1])
    assert model.keep(np.ones(2, bool), after.state, start.state) is after.state


def _grid_imports(path: Path) -> set[str]:
    """The rhpc_env.grid modules ``path`` imports, anywhere in it (type-only ones included)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        found |= {n.split(".")[2] for n in names if n.startswith("rhpc_env.grid.")}
    return found - {path.stem}


def test_grid_modules_import_no_circle():
    graph = {p.stem: _grid_imports(p) for p in GRID.glob("*.py") if p.stem != "__init__"}
    assert "dynamics" not in graph["network"] and not graph["network"]
    done: set[str] = set()

    def visit(module: str, path: tuple[str, ...]) -> None:
        assert module not in path, f"import circle: {' -> '.join(path + (module,))}"
        if module not in done:
            for dep in graph.get(module, ()):
                visit(dep, path + (module,))
            done.add(module)

    for module in graph:
        visit(module, ())


def test_x_is_command_only_for_lagged_gfls(setup):
    """Quasi-static: every x measured; dynamic: the GFLs' x is their command under
    ``control.gfl_x: commanded`` (the default), none under ``measured``."""
    cfg, feeder, model, _, _ = setup
    want = ~feeder.is_gfm if cfg.physics == "dynamic" else np.zeros(cfg.n_dg, bool)
    np.testing.assert_array_equal(model.x_is_command, want)
    if cfg.physics == "dynamic":
        measured = cfg.replace(control=dataclasses.replace(cfg.control, gfl_x="measured"))
        assert not physics.make_physics(measured, feeder).x_is_command.any()


def test_physics_inputs_are_the_setpoints_and_the_bus_loads():
    """One compiled call gives what :func:`setpoints` and :meth:`BusLoads.at` give apart, bit
    for bit: clipped (and lagged) setpoints of s(k+1) and the bus loads of step k + 1, held past
    the path's end."""
    cfg = load_config("islanded").replace(physics="quasi_static")
    params = sim.make_params(cfg, predictor="hold")
    rng = np.random.default_rng(3)
    s_next = rng.normal(0.0, 0.5, (3, cfg.n_dg, 2))
    prev = (rng.uniform(0.1, 1.0, (3, cfg.n_dg)), rng.uniform(0.1, 1.0, (3, cfg.n_dg)))
    path = rng.normal(0.0, 0.1, (3, 6, 2))
    k = np.array([0, 4, 9])
    lagged = params.limits[:5] + (0.25,)
    for limits in (lagged, params.limits):
        got = physics.physics_inputs(s_next, limits, *prev, path, k, params.bus_loads.packed)
        want = setpoints(s_next, limits, *prev) + params.bus_loads.at(path, k + 1)
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(a, b)
    gfl = ~params.feeder.is_gfm  # unlagged (the last): clipped to the limits
    assert (got[0][:, gfl] <= params.p_lim[gfl, 1]).all()
    assert (got[0][:, gfl] >= params.p_lim[gfl, 0]).all()
    last = params.bus_loads.at(path, np.array([5, 5, 5]))[0][2]
    np.testing.assert_array_equal(got[2][2], last)  # step 10 is past the path's end: held
