"""The primary dynamics (rhpc_env.grid.dynamics): network against pandapower, settled runs against
the quasi-static power flow, convergence order, an independent integrator, power balance and the
transient of an islanded load step."""

import dataclasses

import numpy as np
import pandapower as pp
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp

from rhpc_env.config import ConfigError, load_config
from rhpc_env.grid import dynamics as dyn
from rhpc_env.grid.dispatch import dispatch
from rhpc_env.grid.dynamics import gfm_source_net, write_gfm_source_row
from rhpc_env.grid.powerflow import build_feeder, solve
from rhpc_env.lab.pandapower_reference import random_operating_points

MODES = ["grid_connected", "islanded"]
STEP_MW = 0.2  # the load step of the transient tests, spread over the load buses by base share


@pytest.fixture(scope="module", params=MODES)
def case(request):
    """(cfg, feeder, model, dispatched loads and setpoints, each (1, .)) of one mode."""
    cfg = load_config(request.param)
    feeder = build_feeder(cfg)
    plan = dispatch(cfg, feeder)
    loads = feeder.base_p_load_mw[None], feeder.base_q_load_mvar[None]
    return cfg, feeder, dyn.build_dynamics(cfg, feeder=feeder), loads, (
        plan.p_dg_mw[None], plan.q_dg_mvar[None])


def _stepped_load(feeder, step_mw=STEP_MW):
    """The forecast load plus ``step_mw`` spread by base share (Q unchanged), (1, n_bus)."""
    base = feeder.base_p_load_mw
    return (base * (1.0 + step_mw / base.sum()))[None], feeder.base_q_load_mvar[None]


def _perturbed_states(cfg, model, n, rng):
    """Random operating points, their equilibria, and states pushed off them: delta by 0.02 rad
    (not the islanded frame's), Q_m by 0.05 MVAr, P_m by 0.05 MW, GFL outputs anywhere within
    their limits."""
    feeder = model.feeder
    pl, ql, ps, qs = random_operating_points(
        cfg, feeder.base_p_load_mw, feeder.base_q_load_mvar, n, rng)
    state, out = dyn.initialise(model, pl, ql, ps, qs)
    assert out.converged.all()
    kick = rng.normal(0.0, 0.02, state.delta_rad.shape)
    if model.islanded:
        kick[:, model.reference] = 0.0
    (p_lo, p_hi), (q_lo, q_hi) = model.p_lim.T, model.q_lim.T
    state = dataclasses.replace(
        state, delta_rad=state.delta_rad + kick,
        q_m_mvar=state.q_m_mvar + rng.normal(0.0, 0.05, state.q_m_mvar.shape),
        p_m_mw=state.p_m_mw + rng.normal(0.0, 0.05, state.p_m_mw.shape),
        p_gfl_mw=rng.uniform(p_lo, p_hi, state.p_gfl_mw.shape),
        q_gfl_mvar=rng.uniform(q_lo, q_hi, state.q_gfl_mvar.shape))
    return pl, ql, ps, qs, state


def _run(model, state, loads, setpoints, n_steps):
    """``n_steps`` secondary steps at held inputs: the end state and every step's output."""
    outs = []
    for _ in range(n_steps):
        state, out = dyn.step(model, state, *loads, *setpoints)
        outs.append(out)
    return state, outs


# --------------------------------------------------------------------------------------------
# Parameters.


@pytest.mark.parametrize(("field", "value"), [
    ("tau_f_s", 0.0), ("tau_f_s", float("nan")), ("tau_gfl_s", -0.1), ("tau_gfl_s", 2.0),
    ("x_c_pu", 0.0), ("x_c_pu", "0.05"), ("substeps", 0), ("substeps", 2.5),
    ("substeps", True), ("current_limit_pu", 0.0), ("current_limit_pu", float("inf")),
    ("scheme", "euler"),
])
def test_bad_params_name_the_field(field, value):
    with pytest.raises(ConfigError, match=f"dynamics.{field}"):
        dyn.DynamicsParams(**{field: value})


def test_params_are_the_config_section():
    """The config's ``dynamics`` section is DynamicsParams (re-exported here) and the model's
    default parameters."""
    cfg = load_config("islanded")
    cfg = cfg.replace(dynamics=dataclasses.replace(cfg.dynamics, x_c_pu=0.1))
    assert isinstance(cfg.dynamics, dyn.DynamicsParams)
    assert dyn.build_dynamics(cfg).params.x_c_pu == 0.1


def test_too_coarse_substep_names_substeps(case):
    """h <= 0.1 tau_f with Heun (so not 10 ms), <= 0.2 tau_f with RK4 (10 ms, not 20 ms)."""
    cfg, feeder = case[0], case[1]
    with pytest.raises(ConfigError, match="dynamics.substeps"):
        dyn.build_dynamics(cfg, dyn.DynamicsParams(substeps=1, scheme="heun"), feeder)
    dyn.build_dynamics(cfg, dyn.DynamicsParams(substeps=1, scheme="rk4"), feeder)
    with pytest.raises(ConfigError, match="dynamics.substeps"):
        dyn.build_dynamics(cfg.replace(dt_s=0.02), dyn.DynamicsParams(substeps=1), feeder)


# --------------------------------------------------------------------------------------------
# The network at a sub-step against pandapower.


def test_network_agrees_with_pandapower_ext_grids(case):
    """Each GFM bus an ext_grid at our solved |V| and angle (grid-connected the PCC too): the
    rest of the feeder's voltages and every GFM's injection agree to 1e-6, on 100 states."""
    cfg, _, model = case[:3]
    pl, ql, ps, qs, state = _perturbed_states(cfg, model, 100, np.random.default_rng(11))
    out = dyn.solve_network(model, state, pl, ql, ps, qs)
    assert out.converged.all()
    net, gfm_grids = gfm_source_net(cfg, model, behind_x_c=False)
    buses = model.feeder.dg_bus[model.gfm_dg]
    dv = dp = dq = 0.0
    for row in range(len(pl)):
        write_gfm_source_row(net, model, pl, ql, out, row)
        net.ext_grid.loc[gfm_grids, "vm_pu"] = out.vm_pu[row, buses]
        net.ext_grid.loc[gfm_grids, "va_degree"] = out.va_degree[row, buses]
        pp.runpp(net, tolerance_mva=1e-11, max_iteration=30)
        dv = max(dv, np.abs(net.res_bus.vm_pu.values - out.vm_pu[row]).max())
        p_ours = out.p_dg_mw[row, model.gfm_dg]
        q_ours = out.q_dg_mvar[row, model.gfm_dg]
        if not model.islanded:
            p_ours = np.append(out.p_pcc_mw[row], p_ours)
            q_ours = np.append(out.q_pcc_mvar[row], q_ours)
        dp = max(dp, np.abs(net.res_ext_grid.p_mw.values - p_ours).max())
        dq = max(dq, np.abs(net.res_ext_grid.q_mvar.values - q_ours).max())
    assert dv <= 1e-6, f"max |V| error {dv:.3g} pu"
    assert max(dp, dq) <= 1e-6, f"max GFM injection error {dp:.3g} MW, {dq:.3g} MVAr"


def test_norton_sources_agree_with_pandapower_impedances(case):
    """The GFMs as pandapower models them without our Norton algebra: an internal bus at E
    (ext_grid at |E|, arg E) behind an impedance element j X_c. 30 states, 1e-6 pu and MW."""
    cfg, _, model = case[:3]
    pl, ql, ps, qs, state = _perturbed_states(cfg, model, 30, np.random.default_rng(12))
    out = dyn.solve_network(model, state, pl, ql, ps, qs)
    net, grids = gfm_source_net(cfg, model)
    n_bus = model.feeder.n_bus
    err = 0.0
    for row in range(len(pl)):
        write_gfm_source_row(net, model, pl, ql, out, row)
        net.ext_grid.loc[grids, "vm_pu"] = np.abs(out.e[row])
        net.ext_grid.loc[grids, "va_degree"] = np.degrees(np.angle(out.e[row]))
        pp.runpp(net, tolerance_mva=1e-11, max_iteration=30)
        err = max(err, np.abs(net.res_bus.vm_pu.values[:n_bus] - out.vm_pu[row]).max(),
                  np.abs(net.res_ext_grid.loc[grids, "p_mw"].values
                         - out.p_dg_mw[row, model.gfm_dg]).max())
    assert err <= 1e-6, f"max |V| or P_e error {err:.3g}"


# --------------------------------------------------------------------------------------------
# Settled runs against the quasi-static power flow.


def test_initial_state_is_an_equilibrium(case):
    _, _, model, loads, setpoints = case
    state, out = dyn.initialise(model, *loads, *setpoints)
    end, outs = _run(model, state, loads, setpoints, 20)
    for name in ("p_m_mw", "q_m_mvar", "delta_rad", "p_gfl_mw", "q_gfl_mvar"):
        np.testing.assert_allclose(getattr(end, name), getattr(state, name), atol=1e-9)
    np.testing.assert_allclose(outs[-1].vm_pu, out.vm_pu, atol=1e-9)
    assert np.abs(out.freq_dev_hz).max() < 1e-9  # the dispatch balances the forecast load


def test_settled_run_equals_quasi_static_power_flow(case):
    """From states pushed off their equilibria, 3 s later (no load change) every row is back
    at the quasi-static power flow of its setpoints: |V|, every DG's P and Q, the PCC import and
    the frequency to 1e-6. (Islanded, the equilibrium is the quasi-static one because
    :func:`initialise` set V_0 from it; see the next test for setpoints moved after that.)"""
    cfg, feeder, model = case[:3]
    pl, ql, ps, qs, state = _perturbed_states(cfg, model, 8, np.random.default_rng(5))
    _, outs = _run(model, state, (pl, ql), (ps, qs), 300)
    end = outs[-1]
    assert end.converged.all()
    ref = solve(feeder, pl, ql, ps, qs)  # GFL setpoints are drawn inside their limits
    for name in ("vm_pu", "p_dg_mw", "q_dg_mvar", "p_pcc_mw", "q_pcc_mvar", "freq_dev_hz"):
        np.testing.assert_allclose(getattr(end, name), getattr(ref, name), atol=1e-6,
                                   err_msg=name)


def test_islanded_setpoint_change_shares_p_and_frequency_as_quasi_static():
    """Islanded, GFM setpoints moved after initialisation (V_0 held): at rest, P sharing and
    frequency equal the quasi-static flow's to 1e-6, given the same reactive dispatch.

    Why only given it: the quasi-static model holds the reference bus at slack_vm_pu and shares
    the Q mismatch at the fixed ratio 1/n_q, while here each GFM's Q settles where its droop line
    |E| = V_0 + n_q (Q_set - Q) meets what the feeder draws through X_c, so Q sharing depends on
    X_c and on the electrical distance between the GFMs (frequency is one common variable, the
    GFMs' voltages are not). Different Q gives different losses and so slightly different P.
    With the quasi-static Q setpoints set to our settled Q and its slack |V| to ours, its Q
    mismatch is zero and its P and frequency must equal ours; and with the plain setpoints, Q
    differs (asserted, to show the test is not vacuous).
    """
    cfg = load_config("islanded")
    feeder = build_feeder(cfg)
    model = dyn.build_dynamics(cfg, feeder=feeder)
    plan = dispatch(cfg, feeder)
    loads = feeder.base_p_load_mw[None], feeder.base_q_load_mvar[None]
    state, _ = dyn.initialise(model, *loads, plan.p_dg_mw[None], plan.q_dg_mvar[None])
    ps, qs = plan.p_dg_mw[None].copy(), plan.q_dg_mvar[None].copy()
    ps[0, model.gfm_dg] += [0.1, -0.05]
    qs[0, model.gfm_dg] += [0.05, 0.0]
    ps[0, model.gfl_dg[0]] -= 0.05
    _, outs = _run(model, state, loads, (ps, qs), 300)
    end = outs[-1]
    gfm, ref_bus = model.gfm_dg, feeder.dg_bus[model.gfm_dg[model.reference]]
    matched = build_feeder(cfg.replace(network=dataclasses.replace(
        cfg.network, slack_vm_pu=float(end.vm_pu[0, ref_bus]))))
    q_matched = qs.copy()
    q_matched[0, gfm] = end.q_dg_mvar[0, gfm]
    quasi = solve(matched, *loads, ps, q_matched)
    assert abs(quasi.mismatch_q_mvar[0]) < 1e-6
    np.testing.assert_allclose(end.p_dg_mw, quasi.p_dg_mw, atol=1e-6)
    np.testing.assert_allclose(end.freq_dev_hz, quasi.freq_dev_hz, atol=1e-6)
    np.testing.assert_allclose(end.freq_gfm_hz[0], end.freq_dev_hz[0], atol=1e-9)
    plain = solve(feeder, *loads, ps, qs)
    assert np.abs(plain.q_dg_mvar[0, gfm] - end.q_dg_mvar[0, gfm]).max() > 1e-3


# --------------------------------------------------------------------------------------------
# Integration accuracy.


def _step_trajectory(cfg, feeder, substeps, n_steps=200, scheme="rk4"):
    """States and outputs (one row per secondary step) after a 0.2 MW load step at t = 0."""
    model = dyn.build_dynamics(cfg, dyn.DynamicsParams(substeps=substeps, scheme=scheme), feeder)
    plan = dispatch(cfg, feeder)
    setpoints = plan.p_dg_mw[None], plan.q_dg_mvar[None]
    state, _ = dyn.initialise(model, feeder.base_p_load_mw[None],
                              feeder.base_q_load_mvar[None], *setpoints)
    rows = []
    for _ in range(n_steps):
        state, out = dyn.step(model, state, *_stepped_load(feeder), *setpoints)
        rows.append(np.concatenate([out.p_dg_mw[0], out.q_dg_mvar[0], out.vm_pu[0],
                                    state.delta_rad[0], out.freq_dev_hz]))
    return np.array(rows)


@pytest.mark.parametrize(("scheme", "substeps", "ratio"), [
    ("heun", (10, 20, 40), 4.0), ("rk4", (1, 2, 4), 16.0)])
def test_halving_h_changes_a_load_step_trajectory_by_its_order(case, scheme, substeps, ratio):
    """2 s after a 0.2 MW load step, h against h / 2 and h / 4 (Heun from 1 ms, RK4 from the
    default 10 ms).

    A method of order p has global error C h^p, so |x_h - x_{h/2}| = (1 - 2^-p) C h^p and
    successive differences shrink by 2^p: 4 for Heun, 16 for RK4 (asserted to +-12 %). A
    priori for Heun, on the swing mode lambda = -sigma +- j omega (|lambda| ~ 30 /s, sigma ~ 10
    /s) each step's local error is |lambda|^3 h^3 / 6 times the mode's amplitude A, summed over
    its decay (1 / (sigma h) steps): C h^2 ~ |lambda|^3 h^2 A / (6 sigma) = 9e-5 for A = 0.2 MW
    (the whole step) at h = 1 ms. Tolerance 1e-4 (MW, MVAr, pu, rad, Hz) on the first
    difference; measured Heun 1.2e-6 islanded, 3.5e-6 grid-connected, RK4 at 10 ms 8.6e-7 /
    2.5e-6.
    """
    cfg, feeder = case[:2]
    x1, x2, x4 = (_step_trajectory(cfg, feeder, n, scheme=scheme) for n in substeps)
    d1, d2 = np.abs(x1 - x2).max(), np.abs(x2 - x4).max()
    assert d1 <= 1e-4, f"h-halving difference {d1:.3g}"
    assert 0.88 * ratio <= d1 / d2 <= 1.12 * ratio, f"observed order ratio {d1 / d2:.3g}"


def test_default_step_against_a_fine_one(case):
    """The default integrator (RK4, h = dt = 10 ms) against h = 0.1 ms (RK4, 100 sub-steps),
    the 2 s load-step trajectory: within 1e-3 of each quantity's peak deviation (P, Q, |V|,
    delta of the GFMs and the frequency, each the worst element) and 1e-5 absolute (MW, MVAr,
    pu, rad, Hz). Measured: 9.2e-7 / 9.7e-5 of the peak (islanded), 2.6e-6 / 1.2e-4
    (grid-connected)."""
    cfg, feeder = case[:2]
    assert (dyn.DynamicsParams().scheme, dyn.DynamicsParams().substeps) == ("rk4", 1)
    fine = _step_trajectory(cfg, feeder, 100)
    ours = _step_trajectory(cfg, feeder, 1)
    model = dyn.build_dynamics(cfg, feeder=feeder)
    plan = dispatch(cfg, feeder)
    state, out = dyn.initialise(model, feeder.base_p_load_mw[None],
                                feeder.base_q_load_mvar[None], plan.p_dg_mw[None],
                                plan.q_dg_mvar[None])
    start = np.concatenate([out.p_dg_mw[0], out.q_dg_mvar[0], out.vm_pu[0], state.delta_rad[0],
                            out.freq_dev_hz])
    n_dg, n_bus = cfg.n_dg, feeder.n_bus
    groups = [slice(0, n_dg), slice(n_dg, 2 * n_dg), slice(2 * n_dg, 2 * n_dg + n_bus),
              slice(2 * n_dg + n_bus, -1), slice(-1, None)]
    err = np.abs(ours - fine)
    assert err.max() <= 1e-5, f"max difference {err.max():.3g}"
    for cols in groups:
        peak = np.abs(fine[:, cols] - start[cols]).max()
        assert err[:, cols].max() <= 1e-3 * peak + 1e-12, (cols, err[:, cols].max(), peak)


def _reference_rhs(cfg, feeder, model, v_0, loads, setpoints):
    """The model's equations written again, independently of the module: dense Y_aug from
    pandapower's Ybus, the network by LU solves of the nodal equations (to 1e-13), a flat state
    vector [P_m, Q_m, delta, P, Q] for scipy. Returns (rhs, its last network solution)."""
    gfm = [i for i, dg in enumerate(cfg.dgs) if dg.kind == "gfm"]
    gfl = [i for i, dg in enumerate(cfg.dgs) if dg.kind == "gfl"]
    sn = feeder.sn_mva
    rating = np.array([np.hypot(cfg.dgs[i].p_mw, cfg.dgs[i].q_mvar) for i in gfm])
    x_c = dyn.DynamicsParams().x_c_pu * sn / rating
    bus_e = np.array([cfg.dgs[i].bus for i in gfm])
    bus_l = np.array([cfg.dgs[i].bus for i in gfl])
    y = feeder.ybus.copy()
    y[bus_e, bus_e] += 1.0 / (1j * x_c)
    known = [] if cfg.islanded else [0]
    free = np.array([b for b in range(feeder.n_bus) if b not in known])
    lu = scipy.linalg.lu_factor(y[np.ix_(free, free)])
    m_p = np.array([cfg.dgs[i].droop_p_hz_per_mw for i in gfm])
    n_q = np.array([cfg.dgs[i].droop_q_pu_per_mvar for i in gfm])
    (p_load, q_load), (p_set, q_set) = loads, setpoints
    p_cmd = np.clip(p_set[0, gfl], *np.array([cfg.dgs[i].p_limits for i in gfl]).T)
    q_cmd = np.clip(q_set[0, gfl], *np.array([cfg.dgs[i].q_limits for i in gfl]).T)
    n_e, n_l = len(gfm), len(gfl)
    tau_f, tau_gfl = dyn.DynamicsParams().tau_f_s, dyn.DynamicsParams().tau_gfl_s
    ref = gfm.index(cfg.reference_index) if cfg.islanded else None
    last = {"v": np.ones(feeder.n_bus, dtype=complex) * feeder.v_slack}

    def network(e, p_l, q_l):
        s = -(p_load[0] + 1j * q_load[0]) / sn
        s[bus_l] += (p_l + 1j * q_l) / sn
        v = last["v"].copy()
        for _ in range(200):
            i_inj = np.conj(s / v)
            i_inj[bus_e] += e / (1j * x_c)
            rhs = i_inj[free] - (y[np.ix_(free, known)] @ v[known] if known else 0.0)
            v_new = v.copy()
            v_new[free] = scipy.linalg.lu_solve(lu, rhs)
            if np.abs(v_new - v).max() < 1e-13:
                break
            v = v_new
        last["v"] = v_new
        return v_new

    def rhs(_t, x):
        p_m, q_m, delta = x[:n_e], x[n_e:2 * n_e], x[2 * n_e:3 * n_e]
        p_l, q_l = x[3 * n_e:3 * n_e + n_l], x[3 * n_e + n_l:]
        e = (v_0 + n_q * (q_set[0, gfm] - q_m)) * np.exp(1j * delta)
        v = network(e, p_l, q_l)
        s_e = v[bus_e] * np.conj((e - v[bus_e]) / (1j * x_c)) * sn
        dev = m_p * (p_set[0, gfm] - p_m)
        frame = dev[ref] if ref is not None else 0.0
        return np.concatenate([(s_e.real - p_m) / tau_f, (s_e.imag - q_m) / tau_f,
                               2 * np.pi * (dev - frame), (p_cmd - p_l) / tau_gfl,
                               (q_cmd - q_l) / tau_gfl])

    return rhs, last


def test_agrees_with_solve_ivp(case):
    """A 0.2 MW load step with a GFL command step (DG5 +0.1 MW, -0.1 MVAr), 1 s: our run (the
    default scheme and h) against scipy's DOP853 (rtol 1e-10, atol 1e-12) on the independently
    written equations, every state and |V| at every 10 ms, to 1e-3 (measured with the default RK4 at
    h = 10 ms: states 4.6e-9 grid-connected, 1.5e-8 islanded; |V| 1e-10 / 8e-10; Heun at
    h = 1 ms gave 3.2e-6 / 4.3e-6)."""
    cfg, feeder, model, loads, (ps, qs) = case
    state, _ = dyn.initialise(model, *loads, ps, qs)
    ps, qs = ps.copy(), qs.copy()
    ps[0, 4] += 0.1
    qs[0, 4] -= 0.1
    stepped = _stepped_load(feeder)
    rhs, last = _reference_rhs(cfg, feeder, model, state.v_0_pu[0], stepped, (ps, qs))
    last["v"] = state.v[0].copy()
    n_steps = 100
    t_eval = model.dt_s * np.arange(1, n_steps + 1)
    x0 = np.concatenate([state.p_m_mw[0], state.q_m_mvar[0], state.delta_rad[0],
                         state.p_gfl_mw[0], state.q_gfl_mvar[0]])
    sol = solve_ivp(rhs, (0.0, t_eval[-1]), x0, method="DOP853", t_eval=t_eval, rtol=1e-10,
                    atol=1e-12)
    assert sol.success
    ours, vm = [], []
    for _ in range(n_steps):
        state, out = dyn.step(model, state, *stepped, ps, qs)
        ours.append(np.concatenate([state.p_m_mw[0], state.q_m_mvar[0], state.delta_rad[0],
                                    state.p_gfl_mw[0], state.q_gfl_mvar[0]]))
        vm.append(out.vm_pu[0])
    err = np.abs(np.array(ours) - sol.y.T).max()
    assert err <= 1e-3, f"max state difference {err:.3g}"
    vm_ref = []
    for x in sol.y.T:  # the reference network at each reference state
        rhs(0.0, x)
        vm_ref.append(np.abs(last["v"]))
    err_v = np.abs(np.array(vm) - np.array(vm_ref)).max()
    assert err_v <= 1e-3, f"max |V| difference {err_v:.3g} pu"


# --------------------------------------------------------------------------------------------
# Physics of the transient.


def _fine_model(cfg, feeder, **params):
    """A model with dt = h = 1 ms (one sub-step per call), to see every sub-step."""
    return dyn.build_dynamics(cfg.replace(dt_s=0.001), dyn.DynamicsParams(substeps=1, **params),
                              feeder)


def test_power_balance_at_every_substep(case):
    """Supplied minus load equals the losses Re sum_i V_i conj((Ybus V)_i) at every sub-step of
    a load-step transient (4 random rows), to the solver's tolerance (1e-6 MW)."""
    cfg, feeder = case[:2]
    model = _fine_model(cfg, feeder)
    pl, ql, ps, qs, state = _perturbed_states(cfg, model, 4, np.random.default_rng(8))
    pl = pl * 1.1
    worst = 0.0
    for _ in range(300):
        state, out = dyn.step(model, state, pl, ql, ps, qs)
        v = out.vm_pu * np.exp(1j * np.radians(out.va_degree))
        loss = np.einsum("bi,bi->b", v, np.conj(v @ feeder.ybus.T)) * feeder.sn_mva
        worst = max(worst, np.abs(out.p_loss_mw - loss.real).max(),
                    np.abs(out.q_loss_mvar - loss.imag).max())
    assert out.converged.all()
    assert worst <= 1e-6, f"power balance residual {worst:.3g}"


def _peaks(y):
    """Indices of the strict local extrema of ``y``."""
    inner = (y[1:-1] - y[:-2]) * (y[2:] - y[1:-1]) < 0
    return np.flatnonzero(inner) + 1


def test_islanded_load_step_transient():
    """Islanded, +0.2 MW load and DG2 commanded to 0.7 MW (limit 0.5): the centre-of-inertia
    frequency dips (the GFMs pick up the step at once, DG2's 0.1 MW arrives with tau_gfl =
    0.05 s) and settles at the droop value -(GFM pick-up) / sum(1/m_p); the GFMs share the
    pick-up by their droops; the relative swing of the two GFMs is damped (measured: 4.9 Hz,
    damping ratio 0.30 by logarithmic decrement, DESIGN.md 2b's estimate); DG2 rises to its
    limit and never beyond it, every GFL stays inside its limits."""
    cfg = load_config("islanded")
    feeder = build_feeder(cfg)
    model = _fine_model(cfg, feeder)
    plan = dispatch(cfg, feeder)
    ps, qs = plan.p_dg_mw[None].copy(), plan.q_dg_mvar[None].copy()
    state, start = dyn.initialise(model, feeder.base_p_load_mw[None],
                                  feeder.base_q_load_mvar[None], ps, qs)
    ps[0, 1] = 0.7
    _, outs = _run(model, state, _stepped_load(feeder), (ps, qs), 2000)
    f = np.array([o.freq_dev_hz[0] for o in outs])
    p = np.array([o.p_dg_mw[0] for o in outs])
    gfm, gfl = model.gfm_dg, model.gfl_dg
    pick_up = p[-1, gfm] - start.p_dg_mw[0, gfm]
    assert 0.1 < pick_up.sum() < 0.11  # the step less DG2's 0.1 MW, plus the extra losses
    f_ss = -pick_up.sum() / (1.0 / model.m_p).sum()
    np.testing.assert_allclose(f[-1], f_ss, atol=1e-6)
    assert f.min() < 1.1 * f_ss  # the dip, below the settled value (measured 1.12 f_ss)
    np.testing.assert_allclose(pick_up * model.m_p, -f_ss, atol=1e-6)  # shared by droop
    assert p[:, 1].max() <= 0.5 + 1e-12 and p[-1, 1] == pytest.approx(0.5, abs=1e-6)
    assert np.all(p[:, gfl] >= model.p_lim[:, 0] - 1e-12)
    assert np.all(p[:, gfl] <= model.p_lim[:, 1] + 1e-12)
    swing = p[:, gfm[0]] - p[:, gfm[1]]
    swing -= swing[-1]
    ext = _peaks(swing[:600])
    period = 2 * model.dt_s * np.diff(ext[:5]).mean()
    decrement = np.log(np.abs(swing[ext[1]] / swing[ext[3]]))
    zeta = decrement / np.hypot(2 * np.pi, decrement)
    assert 4.0 < 1.0 / period < 6.0, f"swing at {1.0 / period:.3g} Hz"
    assert 0.2 < zeta < 0.4, f"damping ratio {zeta:.3g}"
    assert np.abs(swing[1000:]).max() < 1e-3 * np.abs(swing).max()


def test_current_limit_caps_and_flags():
    """With |I| capped at 1.0 x rating, a 0.2 MW islanded load step pushes DG1 (0.91 x rated
    current at dispatch, 0.99 after the step) over the cap during its swing: flagged, its
    current exactly at the cap, then released; without the cap no flag."""
    cfg = load_config("islanded")
    feeder = build_feeder(cfg)
    plan = dispatch(cfg, feeder)
    setpoints = plan.p_dg_mw[None], plan.q_dg_mvar[None]
    loads = feeder.base_p_load_mw[None], feeder.base_q_load_mvar[None]
    flagged = {}
    for limit in (None, 1.0):
        model = dyn.build_dynamics(cfg, dyn.DynamicsParams(current_limit_pu=limit), feeder)
        state, out = dyn.initialise(model, *loads, *setpoints)
        assert not out.current_limited.any()
        _, outs = _run(model, state, _stepped_load(feeder), setpoints, 100)
        assert all(o.converged.all() for o in outs)
        flagged[limit] = np.array([o.current_limited[0] for o in outs])
        bus = feeder.dg_bus[model.gfm_dg]
        current = np.array([np.hypot(o.p_dg_mw[0, model.gfm_dg], o.q_dg_mvar[0, model.gfm_dg])
                            / o.vm_pu[0, bus] / feeder.sn_mva for o in outs])
        if limit is not None:
            assert current.max() <= model.i_max.max() * (1 + 1e-9)
            assert current[:, 0].max() == pytest.approx(model.i_max[0], rel=1e-9)
    assert not flagged[None].any()
    assert flagged[1.0][:5, 0].all() and not flagged[1.0][-1].any()


def test_non_convergence_is_a_row_flag(case):
    """A row at 30x load fails to converge: flagged, no exception; the other rows of the batch
    step exactly as they would alone."""
    _, _, model, loads, setpoints = case
    state, _ = dyn.initialise(model, *loads, *setpoints)
    both = dataclasses.replace(state, **{f.name: np.repeat(getattr(state, f.name), 2, axis=0)
                                         for f in dataclasses.fields(state)})
    p_load = np.repeat(loads[0], 2, axis=0)
    p_load[1] *= 30.0
    q_load = np.repeat(loads[1], 2, axis=0)
    two = [np.repeat(a, 2, axis=0) for a in setpoints]
    _, out = dyn.step(model, both, p_load * np.array([[1.05], [1.0]]), q_load, *two)
    assert out.converged.tolist() == [True, False]
    alone = dyn.step(model, state, loads[0] * 1.05, loads[1], *setpoints)[1]
    np.testing.assert_array_equal(out.vm_pu[0], alone.vm_pu[0])
