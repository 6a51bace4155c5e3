"""The batched simulator core: determinism, batching, per-member reset, physics bookkeeping."""

import dataclasses

import numpy as np
import pytest

from rhpc_env import sim
from rhpc_env.config import load_config

STEPS = 250


def params_for(mode, **fdi):
    """The quasi-static core (x = the measured output; tests/test_sim_dynamic.py covers the RMS
    model)."""
    cfg = load_config(mode).replace(physics="quasi_static")
    cfg = dataclasses.replace(cfg, fdi=dataclasses.replace(cfg.fdi, **fdi))
    return sim.make_params(cfg, predictor="hold")


@pytest.fixture(scope="module", params=["grid_connected", "islanded"])
def attacked_params(request):
    return params_for(request.param, attack="exponential")


def rollout(params, seeds, steps=STEPS):
    state = sim.reset(params, sim.rngs_from_seeds(seeds))
    xs = [state.x]
    for _ in range(steps):
        state, _ = sim.step(params, state)
        xs.append(state.x)
    return np.stack(xs, axis=1), state


def test_same_seed_same_trajectory(attacked_params):
    a, _ = rollout(attacked_params, [3])
    b, _ = rollout(attacked_params, [3])
    np.testing.assert_array_equal(a, b)
    c, _ = rollout(attacked_params, [4])
    assert not np.allclose(a, c)


def test_member_alone_equals_member_in_batch(attacked_params):
    alone, _ = rollout(attacked_params, [11])
    batch, _ = rollout(attacked_params, [5, 11, 7])
    # bit for bit: every row's arithmetic is its own (power flow, LSTM, dynamics)
    np.testing.assert_array_equal(batch[1], alone[0])


@pytest.mark.parametrize("mode", ["grid_connected", "islanded"])
def test_dynamic_lstm_member_alone_equals_member_in_batch(mode):
    """The default physics (RMS dynamics) and predictor (the LSTM) too, in a batch that runs
    the LSTM over more than one chunk of links: a seed's trajectory is the same bits alone and
    as the 71st of 80 members (1,440 links: two chunks)."""
    cfg = load_config(mode).replace(episode_steps=200)
    cfg = dataclasses.replace(cfg, fdi=dataclasses.replace(cfg.fdi, attack="exponential",
                                                           start_s=0.5))
    params = sim.make_params(cfg, predictor="lstm")
    alone, _ = rollout(params, [70], steps=120)
    batch, _ = rollout(params, list(range(80)), steps=120)
    np.testing.assert_array_equal(batch[70], alone[0])


def test_reset_members_restarts_only_those_rows(attacked_params):
    params = attacked_params
    state = sim.reset(params, sim.rngs_from_seeds([1, 2]))
    for _ in range(40):
        state, _ = sim.step(params, state)
    other_before = state.x[0].copy()
    grid_before = state.grid
    state = sim.reset_members(params, state, np.array([False, True]), sim.rngs_from_seeds([9]))
    assert state.k.tolist() == [40, 0]
    np.testing.assert_array_equal(state.x[0], other_before)
    # the grid result too: the kept row as it was, the restarted one its initial power flow
    fresh = sim.reset(params, sim.rngs_from_seeds([9])).grid
    for name in ("vm_pu", "p_dg_mw", "p_load_mw", "freq_dev_hz", "v_complex", "converged"):
        np.testing.assert_array_equal(getattr(state.grid, name)[0], getattr(grid_before, name)[0])
        np.testing.assert_array_equal(getattr(state.grid, name)[1], getattr(fresh, name)[0])
    restarted = [state.x[1]]
    for _ in range(STEPS):
        state, _ = sim.step(params, state)
        restarted.append(state.x[1])
    alone, _ = rollout(params, [9])
    np.testing.assert_array_equal(np.stack(restarted), alone[0])


def test_power_balance_and_x_definition_every_step():
    params = params_for("islanded")
    state = sim.reset(params, sim.rngs_from_seeds([0]))
    for _ in range(120):
        state, info = sim.step(params, state)
        g = info.grid
        balance = g.p_dg_mw.sum(-1) + g.p_pcc_mw - g.p_load_mw.sum(-1) - g.p_loss_mw
        assert np.abs(balance).max() < 1e-6
        x_p = (g.p_dg_mw - params.p_base) / np.abs(params.p_base)
        np.testing.assert_allclose(state.x[..., 0], x_p)


def test_episode_starts_balanced_at_x_zero(attacked_params):
    state = sim.reset(attacked_params, sim.rngs_from_seeds([0, 1]))
    np.testing.assert_allclose(state.x, 0.0, atol=1e-7)
    np.testing.assert_allclose(state.x_pcc, 0.0, atol=1e-7)


def test_attack_free_twin_sees_no_injection(attacked_params):
    twin = np.array([True, False])
    state = sim.reset(attacked_params, sim.rngs_from_seeds([2, 2]), attacked=twin)
    saw = np.zeros(2)
    for _ in range(STEPS):
        state, info = sim.step(attacked_params, state)
        saw += np.abs(info.phi).sum(axis=(1, 2, 3))
    assert saw[0] > 0 and saw[1] == 0


def test_gfl_outputs_never_leave_limits_and_rhpc_state_stays_in_box():
    params = params_for("grid_connected")
    state = sim.reset(params, sim.rngs_from_seeds([0]))
    lo, hi = params.protocol.lo, params.protocol.hi
    gfl = ~params.protocol.is_gfm
    for _ in range(params.n_steps):
        state, info = sim.step(params, state)
        p = info.grid.p_dg_mw[0]
        assert np.all(p[gfl] <= params.p_lim[gfl, 1] + 1e-12)
        assert np.all(p[gfl] >= params.p_lim[gfl, 0] - 1e-12)
        assert np.all(state.s[0][gfl] <= hi[gfl] + 1e-12)
        assert np.all(state.s[0][gfl] >= lo[gfl] - 1e-12)


def test_non_converged_member_is_frozen_and_flagged():
    params = params_for("islanded")
    state = sim.reset(params, sim.rngs_from_seeds([0, 1]))
    state, _ = sim.step(params, state)
    huge = state.load_path.copy()
    huge[1, 2:] = [400.0, 300.0]  # a collapse-sized load step on member 1 only
    state = dataclasses.replace(state, load_path=huge)
    for _ in range(3):
        state, info = sim.step(params, state)
    assert state.alive.tolist() == [True, False]
    assert np.isfinite(state.x).all()


def test_attack_free_trajectories_shape():
    from rhpc_env.lab.trajectories import attack_free_trajectories

    cfg = load_config("islanded")
    out = attack_free_trajectories(cfg, [0, 1], 30)
    assert out.shape == (2, 31, cfg.n_dg, 2) and np.isfinite(out).all()
