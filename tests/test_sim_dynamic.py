"""The simulator under ``physics: dynamic`` (DESIGN.md 2b wired into rhpc_env.sim): env episodes
and checkers, determinism, a settled run against the quasi-static one, per-member reset, the
islanded frequency transient, config errors and failing rows."""

import dataclasses

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env

import rhpc_env
from rhpc_env import sim
from rhpc_env.config import ConfigError, load_config, read_yaml, resolve_path, scenario_from_dict
from rhpc_env.envs.single import AttackerEnv
from rhpc_env.grid.powerflow import solve
from rhpc_env.lab import studies

MODES = ["grid_connected", "islanded"]
GRID_KEYS = {"freq_hz", "delta_rad", "p_cmd_mw", "q_cmd_mvar", "current_limited"}


def dynamic(cfg, **changes):
    return cfg.replace(physics="dynamic", **changes)


def rollout(params, seeds, steps, injection=None):
    """States after reset and after each of ``steps`` steps."""
    state = sim.reset(params, sim.rngs_from_seeds(seeds))
    states = [state]
    for _ in range(steps):
        state, _ = sim.step(params, state, injection=injection)
        states.append(state)
    return states


def trajectory(states, row=slice(None)):
    """(T + 1, ...) x, commanded s, DG outputs, GFM angles of the rows ``row``, concatenated."""
    return np.stack([np.concatenate([
        st.x[row].ravel(), st.s[row].ravel(), st.grid.p_dg_mw[row].ravel(),
        st.grid.q_dg_mvar[row].ravel(), st.dyn.delta_rad[row].ravel()]) for st in states])


@pytest.fixture(scope="module", params=MODES)
def attacked(request):
    """Dynamic params of one mode with the paper's case-study faults (exponential FDI)."""
    return sim.make_params(studies.case_study_config(request.param, physics="dynamic"),
                           predictor="hold")


# --------------------------------------------------------------------------------------------
# The env layer.


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("protocol", ["rhpc", "traditional"])
def test_dynamic_episode_through_parallel_env(mode, protocol):
    """A whole episode with random attacker and defender actions: finite observations and
    rewards, every network solve converged, the dynamic grid keys in info."""
    cfg = load_config(mode)
    cfg = dynamic(cfg, control=dataclasses.replace(cfg.control, protocol=protocol))
    env = rhpc_env.parallel_env(cfg, predictor="hold")
    obs, info = env.reset(seed=0)
    rng = np.random.default_rng(0)
    steps = 0
    while env.agents:
        actions = {a: rng.uniform(-1, 1, env.action_space(a).shape).astype(np.float32)
                   for a in env.agents}
        obs, rew, term, trunc, info = env.step(actions)
        steps += 1
        assert all(np.isfinite(o).all() for o in obs.values())
        assert all(np.isfinite(r) for r in rew.values())
    assert steps == cfg.episode_steps and all(trunc.values()) and not any(term.values())
    grid = info["defender"]["grid"]
    assert info["defender"]["powerflow_converged"] is True
    assert GRID_KEYS <= set(grid)
    assert grid["freq_hz"].shape == grid["delta_rad"].shape == (2,)
    assert grid["p_cmd_mw"].shape == grid["p_dg_mw"].shape == (cfg.n_dg,)
    assert grid["current_limited"].dtype == bool


def test_quasi_static_info_keys_unchanged():
    env = rhpc_env.parallel_env(load_config("islanded").replace(physics="quasi_static"),
                                predictor="hold")
    _, info = env.reset(seed=0)
    assert not GRID_KEYS & set(info["defender"]["grid"])


@pytest.mark.parametrize("mode", MODES)
def test_gymnasium_checker_passes_dynamic(mode):
    cfg = dynamic(load_config(mode), episode_steps=60)
    cfg = cfg.replace(fdi=dataclasses.replace(cfg.fdi, start_s=0.2))
    gym_check_env(AttackerEnv(cfg, predictor="hold"))


# --------------------------------------------------------------------------------------------
# Determinism, batching, per-member reset.


def test_same_seed_same_trajectory_alone_and_in_a_batch(attacked):
    alone = trajectory(rollout(attacked, [3], 200))
    again = trajectory(rollout(attacked, [3], 200))
    np.testing.assert_array_equal(alone, again)
    batch = rollout(attacked, [5, 3, 7, 11], 200)
    np.testing.assert_array_equal(trajectory(batch, 1), alone)
    assert not np.allclose(trajectory(batch, 0), alone)


def test_reset_members_restarts_only_masked_rows(attacked):
    """The restarted row is exactly a fresh reset of its generator (dynamic state and network
    output included) and then runs as that member alone; the other rows are untouched."""
    params = attacked
    state = rollout(params, [1, 2, 4], 40)[-1]
    kept = [trajectory([state], row)[0] for row in (0, 2)]
    state = sim.reset_members(params, state, np.array([False, True, False]),
                              sim.rngs_from_seeds([9]))
    assert state.k.tolist() == [40, 0, 40]
    for row, before in zip((0, 2), kept, strict=True):
        np.testing.assert_array_equal(trajectory([state], row)[0], before)
    fresh = sim.reset(params, sim.rngs_from_seeds([9]))
    for part, new in ((state.dyn, fresh.dyn), (state.dyn_out, fresh.dyn_out)):
        for f in dataclasses.fields(part):
            if isinstance(getattr(part, f.name), np.ndarray):
                np.testing.assert_array_equal(getattr(part, f.name)[1], getattr(new, f.name)[0])
    restarted = [state]
    for _ in range(100):
        state, _ = sim.step(params, state)
        restarted.append(state)
    np.testing.assert_array_equal(trajectory(restarted, 1), trajectory(rollout(params, [9], 100)))


# --------------------------------------------------------------------------------------------
# Physics.


def _quiet(mode, physics):
    """The scenario with no load fluctuation and no attack (channel faults as configured)."""
    cfg = load_config(mode)
    return cfg.replace(physics=physics, load=dataclasses.replace(cfg.load, profile="none"),
                       fdi=dataclasses.replace(cfg.fdi, attack=None))


@pytest.mark.parametrize("mode", MODES)
def test_settled_dynamic_run_matches_quasi_static(mode):
    """No load change, no attack, 3 s: the dynamic run's network equals the quasi-static run's
    (same seed) and the quasi-static power flow at its own commands, to 1e-6 (|V|, every DG's
    P and Q, the PCC import, the frequency)."""
    ends = {}
    for physics in ("quasi_static", "dynamic"):
        params = sim.make_params(_quiet(mode, physics), predictor="hold")
        ends[physics] = rollout(params, [0], 300)[-1]
    dyn, quasi = ends["dynamic"], ends["quasi_static"]
    at_commands = solve(params.feeder, dyn.grid.p_load_mw, dyn.grid.q_load_mvar, dyn.p_out,
                        dyn.q_out)
    names = ("vm_pu", "p_dg_mw", "q_dg_mvar", "p_pcc_mw", "q_pcc_mvar", "freq_dev_hz")
    for ref in (quasi.grid, at_commands):
        for name in names:
            np.testing.assert_allclose(getattr(dyn.grid, name), getattr(ref, name), atol=1e-6,
                                       err_msg=name)
    np.testing.assert_allclose(dyn.x, quasi.x, atol=1e-6)


def test_islanded_ramp_frequency_transient_and_gfl_limits(capsys):
    """The islanded load ramps (no attack): the dynamic model's peak |Delta f| (centre of
    inertia) exceeds the quasi-static one (measured 0.0099 against 0.0080 Hz on seed 0, hold
    predictor; 0.0106 Hz for the GFMs' own), each
    GFM's own frequency swings further, the frequency is restored at the end, and no GFL output
    ever leaves its limits."""
    cfg = load_config("islanded")
    cfg = cfg.replace(fdi=dataclasses.replace(cfg.fdi, attack=None))
    peaks = {}
    for physics in ("quasi_static", "dynamic"):
        params = sim.make_params(cfg.replace(physics=physics), predictor="hold")
        states = rollout(params, [0], cfg.episode_steps)
        assert states[-1].alive.all()
        f = np.array([st.grid.freq_dev_hz[0] for st in states])
        peaks[physics] = np.abs(f).max()
        p = np.array([st.grid.p_dg_mw[0] for st in states])
        q = np.array([st.grid.q_dg_mvar[0] for st in states])
        gfl = ~params.feeder.is_gfm
        for out, lim in ((p, params.p_lim), (q, params.q_lim)):
            assert np.all(out[:, gfl] >= lim[gfl, 0] - 1e-12)
            assert np.all(out[:, gfl] <= lim[gfl, 1] + 1e-12)
    f_gfm = np.array([st.dyn_out.freq_gfm_hz[0] for st in states])
    with capsys.disabled():
        print(f"\nislanded ramp, seed 0: peak |f_coi| quasi-static {peaks['quasi_static']:.4g} "
              f"Hz, dynamic {peaks['dynamic']:.4g} Hz, per GFM {np.abs(f_gfm).max():.4g} Hz")
    assert peaks["dynamic"] > peaks["quasi_static"]
    assert np.abs(f_gfm).max() >= peaks["dynamic"]
    assert abs(f[-1]) < 1e-3


# --------------------------------------------------------------------------------------------
# Config and failures.


def _packaged(mode):
    return read_yaml(resolve_path(mode))


@pytest.mark.parametrize(("changes", "field"), [
    ({"dynamics": {"tau_f_s": 0.0}}, "dynamics.tau_f_s"),
    ({"dynamics": {"tau_gfl_s": 2.0}}, "dynamics.tau_gfl_s"),
    ({"dynamics": {"x_c_pu": -0.1}}, "dynamics.x_c_pu"),
    ({"dynamics": {"substeps": 2.5}}, "dynamics.substeps"),
    ({"dynamics": {"substeps": 0}}, "dynamics.substeps"),
    ({"dynamics": {"current_limit_pu": 20.0}}, "dynamics.current_limit_pu"),
    ({"dynamics": {"tau_filter": 0.1}}, "dynamics.tau_filter"),
    ({"physics": "dynamic", "dynamics": {"substeps": 1, "scheme": "heun"}},
     "dynamics.substeps"),
    ({"physics": "dynamic", "dt_s": 0.25}, "dynamics.substeps"),
    ({"dynamics": {"scheme": "euler"}}, "dynamics.scheme"),
    ({"physics": "rms"}, "physics"),
])
def test_config_errors_name_the_field(changes, field):
    data = {**_packaged("islanded"), **changes}
    if "dynamics" in changes:
        data["dynamics"] = {**_packaged("islanded")["dynamics"], **changes["dynamics"]}
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        scenario_from_dict(data)


def test_gfl_lag_rule():
    """Under physics: dynamic the GFL lag is dynamics.tau_gfl_s; control.gfl_lag_s must be 0.
    Under quasi_static the dynamics section's sub-step is not checked (it is not used)."""
    data = {**_packaged("grid_connected"), "physics": "quasi_static"}
    data["control"] = {"gfl_lag_s": 0.05}
    assert scenario_from_dict(data).control.gfl_lag_s == 0.05
    with pytest.raises(ConfigError, match="control.gfl_lag_s"):
        scenario_from_dict({**data, "physics": "dynamic"})
    coarse = {**data, "control": {}, "dynamics": {"substeps": 1}}
    assert scenario_from_dict(coarse).dynamics.substeps == 1


def test_step_never_raises_on_a_failing_row():
    """Row 1 of a dynamic batch gets a collapse-sized load from step 3 and row 2 1e12
    injections: no exception; row 1 is flagged (alive False) and keeps its last good state,
    rows 0 and 2 step on; row 0 is exactly the member alone."""
    params = sim.make_params(dynamic(load_config("islanded")), predictor="hold")
    state = sim.reset(params, sim.rngs_from_seeds([0, 1, 2]))
    huge = state.load_path.copy()
    huge[1, 3:] = [400.0, 300.0]
    state = dataclasses.replace(state, load_path=huge)
    injection = np.zeros(state.held.shape)
    injection[2] = 1e12
    alone = rollout(params, [0], 10)
    for k in range(10):
        state, info = sim.step(params, state, injection=injection)
        np.testing.assert_array_equal(state.x[0], alone[k + 1].x[0])
    assert state.alive.tolist() == [True, False, True]
    assert not info.converged[1]
    for f in dataclasses.fields(state.dyn):
        assert np.isfinite(getattr(state.dyn, f.name)[1]).all()
