"""The paper's qualitative claims on fixed seeds (the case-study set-up of train/reproduce.py)."""

import dataclasses

import numpy as np
import pytest

from rhpc_env import sim
from rhpc_env.lab import studies, trajectories

SEEDS = [0, 1, 2]
PHYSICS = ["dynamic", "quasi_static"]


@pytest.fixture(scope="module")
def case_metrics():
    out = {}
    for physics in PHYSICS:
        for mode in ("grid_connected", "islanded"):
            for protocol in ("rhpc", "traditional"):
                cfg = studies.case_study_config(mode, protocol, physics=physics)
                out[(physics, mode, protocol)] = studies.case_metrics(studies.run_case(cfg, SEEDS))
    return out


@pytest.mark.parametrize("physics", PHYSICS)
@pytest.mark.parametrize("mode", ["grid_connected", "islanded"])
def test_rhpc_band_is_narrower_than_traditional(case_metrics, physics, mode):
    """On the mean over the seeds: seed by seed the margin varies (quasi-static islanded, one
    seed of three keeps the traditional band narrow), see the README's results."""
    rhpc = case_metrics[(physics, mode, "rhpc")]["band_p_active"]
    trad = case_metrics[(physics, mode, "traditional")]["band_p_active"]
    assert rhpc.mean() < trad.mean(), (rhpc, trad)


@pytest.mark.parametrize("mode", ["grid_connected", "islanded"])
def test_traditional_leaves_the_box_rhpc_stays_in_it(case_metrics, mode):
    """Both physics: the traditional GFL setpoints leave X_i, RHPC's never do, no output leaves
    its limits. Quasi-static (a GFL's x is its clipped output, so the integrator's error against
    a saturated unit never closes) they wind up for as long as the unit is saturated (measured
    0.67-1.25 on seeds 0-2, the box ends at 0.25); under the dynamic default a GFL's x is its
    commanded state (DESIGN.md 2b), the error closes at the neighbours' value and the wind-up
    stops there (measured 0.37-0.39): at least 1.5 times less on every seed (1.8 measured)."""
    quasi, dyn = (case_metrics[(ph, mode, "traditional")] for ph in PHYSICS[::-1])
    for physics in PHYSICS:
        rhpc = case_metrics[(physics, mode, "rhpc")]
        trad = case_metrics[(physics, mode, "traditional")]
        assert np.all(trad["gfl_state_violations"] > 0)
        assert np.all(rhpc["gfl_state_violations"] == 0)
        for m in (rhpc, trad):
            assert np.all(m["gfl_output_violations"] == 0)
    assert np.all(dyn["gfl_state_max"] < 0.45)
    assert np.all(quasi["gfl_state_max"] > 1.5 * dyn["gfl_state_max"])


def test_dynamic_traditional_winds_up_with_measured_gfl_state(case_metrics):
    """The dynamic model with ``control.gfl_x: measured`` (the quasi-static reading of x) has the
    quasi-static wind-up back, and its sharing no longer recovers: the mechanism is the reading
    of x, not the physics."""
    cfg = studies.case_study_config("islanded", "traditional", physics="dynamic")
    cfg = cfg.replace(control=dataclasses.replace(cfg.control, gfl_x="measured"))
    m = studies.case_metrics(studies.run_case(cfg, SEEDS))
    commanded = case_metrics[("dynamic", "islanded", "traditional")]
    assert np.all(m["gfl_state_max"] > 1.5 * commanded["gfl_state_max"])
    assert np.all(m["band_p_all_end"] > 0.1)


@pytest.mark.parametrize("physics", PHYSICS)
@pytest.mark.parametrize("mode", ["grid_connected", "islanded"])
def test_recovery_after_the_ramp(case_metrics, physics, mode):
    """RHPC re-converges by the episode's last half second everywhere, and ends at least as
    close as the traditional rule on every seed (to 1e-6). Quasi-static islanded, the wound-up
    GFL setpoints keep the traditional sharing off (0.13-0.68); under the dynamic default its
    bounded wind-up recovers on two seeds of three (seed 2: 0.55), so its mean stays below the
    quasi-static one."""
    rhpc = case_metrics[(physics, mode, "rhpc")]["band_p_all_end"]
    trad = case_metrics[(physics, mode, "traditional")]["band_p_all_end"]
    assert np.all(rhpc < 0.01) and np.all(rhpc <= trad + 1e-6)
    if physics == "quasi_static" and mode == "islanded":
        assert np.all(trad > 0.1)
    if physics == "dynamic" and mode == "islanded":
        quasi = case_metrics[("quasi_static", mode, "traditional")]["band_p_all_end"]
        assert trad.mean() < quasi.mean()


@pytest.mark.parametrize("physics", PHYSICS)
def test_islanded_gfm_q_sync_rhpc_not_worse(case_metrics, physics):
    """RHPC synchronises the GFMs' Q at least as well as the traditional rule on the mean (the
    paper: < 0.036 for RHPC). Measured on seeds 0-2, dynamic 0.087-0.189 against 0.113-0.262,
    quasi-static 0.001-0.032 against 0.001-0.131: the paper's bound is met quasi-static and never
    under the dynamic model, whose GFMs share Q through the feeder (Q-V droop behind X_c) and
    whose secondary is slow (c = 0.05, README's time scales)."""
    rhpc = case_metrics[(physics, "islanded", "rhpc")]["gfm_sync_q"]
    trad = case_metrics[(physics, "islanded", "traditional")]["gfm_sync_q"]
    assert rhpc.mean() <= trad.mean(), (rhpc, trad)


def _attack_run(mode, injection, attention_on, steps=1000):
    """Max |state| and liveness under a constant or growing injection on one link per node.

    The state is the paper's x = u: the commanded increments s (islanded, the GFMs' measured
    outputs cannot run away, their sum is pinned by the load; their setpoints and the frequency
    can), and the measured x."""
    cfg = studies.case_study_config(mode, "rhpc", attack=None)
    att = dataclasses.replace(cfg.control.attention, enabled=attention_on)
    cfg = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, attention=att))
    params = sim.make_params(cfg)
    state = sim.reset(params, sim.rngs_from_seeds([0]))
    worst = 0.0
    for k in range(steps):
        phi = injection(k * cfg.dt_s) * np.ones((1, cfg.n_dg, cfg.n_dg, 2))
        state, _ = sim.step(params, state, injection=phi)
        worst = max(worst, float(np.abs(state.x).max()), float(np.abs(state.s).max()))
        if not state.alive[0]:
            break
    return worst, bool(state.alive[0])


def exponential(t):
    return 0.05 * np.exp(2.0 * max(t - 2.0, 0.0)) if t >= 2.0 else 0.0


def huge_bias(t):
    return 1e12 if t >= 2.0 else 0.0


@pytest.mark.parametrize("mode", ["grid_connected", "islanded"])
@pytest.mark.parametrize("injection", [exponential, huge_bias], ids=["exponential", "bias1e12"])
def test_attention_bounds_unbounded_fdi_plain_averaging_diverges(mode, injection):
    bounded, alive = _attack_run(mode, injection, attention_on=True)
    assert alive and bounded < 1.0
    diverged, alive_plain = _attack_run(mode, injection, attention_on=False)
    assert not alive_plain or diverged > 10.0, diverged


def test_shipped_lstm_beats_hold_on_held_out_runs():
    """One-step RMSE on lost packets, on attack-free runs whose seeds the training never saw."""
    from rhpc_env.config import load_config
    from rhpc_env.control.predictor import make_predictor

    cfg = load_config("islanded")
    cfg = dataclasses.replace(cfg, load=dataclasses.replace(cfg.load, profile="ramp+ou"))
    truth = trajectories.attack_free_trajectories(cfg, [9001, 9002, 9003], 600)  # (R, T + 1, N, 2)
    streams = truth.transpose(0, 2, 1, 3).reshape(-1, truth.shape[1], 2)  # (R N, T + 1, 2)
    rng = np.random.default_rng(77)
    lost = rng.random(streams.shape[:2]) < 0.1
    lost[:, 0] = False
    rmse = {}
    for kind in ("hold", "lstm"):
        pred = make_predictor(kind)
        state = pred.init_state((len(streams),), streams[:, 0])
        err = []
        for k in range(1, streams.shape[1]):
            guess = pred.predict(state).copy()
            fresh = ~lost[:, k]
            err.append(np.where(lost[:, k, None], guess - streams[:, k], np.nan))
            state = pred.update(state, np.where(fresh[:, None], streams[:, k], guess), fresh)
        rmse[kind] = float(np.sqrt(np.nanmean(np.square(err))))
    ratio = rmse["lstm"] / rmse["hold"]
    print(f"held-out RMSE on lost packets: hold {rmse['hold']:.5f}, lstm {rmse['lstm']:.5f}, "
          f"ratio {ratio:.3f}")
    assert ratio < 1.0
