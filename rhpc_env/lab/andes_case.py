"""ANDES cases of the primary dynamics (``dynamics.py``): the cross-check of tests/test_andes.py.

ANDES (Cui, Li and Tomsovic 2021, https://github.com/CURENT/andes) is an optional dependency
(``pip install rhpc-env[andes]``); it is imported only inside :func:`build_system` (and
:func:`timing`), so this module imports, and builds our side of a case, without it.

With n_q = 0 (constant |E|) our grid-forming DG is, equation for equation, ANDES's classical
machine GENCLS. Ours, on the DG's rating S_n (MVA), with m_p in Hz/MW and f_n the nominal
frequency::

    tau_f dP_m/dt = P_e - P_m,   Delta f = m_p (P_set - P_m),   d delta/dt = 2 pi Delta f.

Write omega = 1 + Delta f / f_n (pu). Then P_m = P_set - (f_n / m_p) (omega - 1), so
dP_m/dt = -(f_n / m_p) d omega/dt and the filter becomes the swing equation

    (tau_f f_n / m_p) d omega/dt = P_set - P_e - (f_n / m_p) (omega - 1)          (MW),

which on S_n is GENCLS's M d omega/dt = tm - te - D (omega - 1), d delta/dt = 2 pi f_n (omega - 1)
with (:func:`gencls_params`)

    m_p,pu = m_p S_n / f_n   (pu of frequency per pu of power),
    M = tau_f / m_p,pu  (s, "2H"),   D = 1 / m_p,pu  (pu),   tm = P_set / S_n,

te = P_e / S_n (GENCLS's air-gap power equals the terminal P_e with ra = 0), xd1 = X_c (pu on
S_n) and GENCLS's constant EMF vf = |E|. On the default DGs (m_p = 0.5 Hz/MW, S_n = 1 MVA,
tau_f = 0.05 s, f_n = 60 Hz): m_p,pu = 1/120, M = 6 s, D = 120. The map is exact, so the two models
differ only by their integrators (ANDES: implicit trapezoid, order 2; ours: RK4 by default).

The case (:func:`build_system`) is taken from our own model, not rebuilt from pandapower, so that
both sides solve the same network: one ANDES ``Line`` per off-diagonal entry of the feeder's Ybus
(``FeederModel.ybus``, pandapower's, on ``sn_mva``), a ``Shunt`` where a row does not sum to
zero, one ``PQ`` per loaded bus, the GFLs as constant-power ``PQ`` injections at their outputs,
and the GFMs as GENCLS behind a ``Slack`` (the reference GFM) or ``PV`` static generator whose
setpoints (|V| at every GFM bus, P_e of the others) are our equilibrium's, so ANDES's power flow
reproduces our initial state and its GENCLS initialise to our E and delta.

Loads: ANDES converts PQ loads to constant impedance before a time-domain run (``PQ.config``
p2p = 0, p2z = 1 by default); ours are constant power, so :func:`build_system` sets p2p = q2q = 1,
p2z = q2z = 0 (and pq2z = 0, no switching to impedance at low voltage). A time-domain load change
must then act on the constant ``PQ.Ppf`` (the power the TDS equations use), not on ``p0`` (used
by the power flow only): the step is an ``Alter`` event setting Ppf to the stepped load.

The cross-check case of tests/test_andes.py and of the benchmark (``python -m rhpc_env.lab.bench
env``, ``speedup_vs_andes``): :func:`feeder_case` (the islanded case33bw scenario, a 0.2 MW load
step at t = 0.1 s spread by base share, h = 1 ms), :func:`run_ours` and :func:`run_andes` (the same
2 s run on each side) and :func:`timing` (their wall times, best of a few runs each). """

from __future__ import annotations

import dataclasses
import gc
import math
import time
import types
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from rhpc_env.config import DynamicsParams, ScenarioConfig, load_config
from rhpc_env.grid import dynamics as dyn
from rhpc_env.grid.dynamics import DynamicModel, DynamicsOutput
from rhpc_env.grid.powerflow import FeederModel, build_feeder

SYSTEM_MVA = 100.0  # ANDES's system base (PQ p0/q0, static-generator setpoints, Ppf are on it)
T_STEP_S = 0.1  # the cross-check cases' load step time (s)
T_END_S = 2.0  # their run length (s)
H_S = 1e-3  # their time step, both sides (s)
STEP_MW = 0.2  # their load step (MW in all)


def gencls_params(m_p_hz_per_mw: float, tau_f_s: float, s_n_mva: float,
                  f_n_hz: float) -> tuple[float, float]:
    """GENCLS (M in s, D in pu), both on the machine base ``s_n_mva``, of a GFM with droop
    ``m_p_hz_per_mw`` and power-filter time constant ``tau_f_s`` (module docstring)."""
    m_p_pu = m_p_hz_per_mw * s_n_mva / f_n_hz
    return tau_f_s / m_p_pu, 1.0 / m_p_pu


@dataclass
class AndesResult:
    """One ANDES time-domain run, on ANDES's own time grid.

    Attributes:
        t_s: (n_t,) times.
        freq_gfm_hz: (n_t, n_gfm) each GFM's frequency deviation (omega - 1) f_n.
        p_gfm_mw, q_gfm_mvar: (n_t, n_gfm) each GFM's terminal P_e, Q_e.
        vm_pu: (n_t, n_bus) bus voltage magnitudes.
        wall_s: wall time of ``TDS.run`` alone.
        exit_code: ANDES's ``System.exit_code`` (0: clean).
        busted: ANDES's TDS gave up.
    """

    t_s: np.ndarray
    freq_gfm_hz: np.ndarray
    p_gfm_mw: np.ndarray
    q_gfm_mvar: np.ndarray
    vm_pu: np.ndarray
    wall_s: float
    exit_code: int
    busted: bool


def build_system(
    model: DynamicModel, out0: DynamicsOutput, p_load_mw: np.ndarray, q_load_mvar: np.ndarray,
    p_step_mw: np.ndarray, *, t_step_s: float, tf_s: float, h_s: float, f_n_hz: float = 60.0,
    vn_kv: float = 12.66, tol: float = 1e-10, pq_config: dict | None = None,
    event: str = "alter", event_eps_s: float | None = None,
):
    """An ANDES ``System`` (set up, power flow solved, TDS configured) of ``model`` at its
    equilibrium ``out0`` (row 0 of :func:`dynamics.initialise`'s output; n_q must be 0), the loads
    (n_bus,) and a load step ``p_step_mw`` (n_bus,) applied at ``t_step_s`` by ``Alter`` events on
    the PQ loads' Ppf. Fixed step ``h_s`` (no shrinking) to ``tf_s``, Newton tolerance ``tol`` on
    the largest variable update (ANDES's default 1e-4 gives the same trajectories here to 1e-8
    of the peak: its Newton converges quadratically; the tight value is only a margin).
    ``pq_config`` overrides the PQ conversion weights (default: constant power). ``event``:
    ``"alter"`` sets the loads' Ppf, ``"toggle"`` connects a second PQ load per stepped bus
    (the same step under constant power). ``event_eps_s``: ANDES brackets every event time t_e
    with extra steps at t_e -+ 1e-4 s and its trapezoid takes the step t_e -> t_e + 1e-4 with the
    pre-event derivative, which delays the response by about 5e-5 s; a smaller value here
    (passed to ``System.store_switch_times``) shrinks that delay (tests/test_andes.py)."""
    import andes

    if not model.islanded:
        raise ValueError("build_system: islanded models only (no infinite bus in the case)")
    if event not in ("alter", "toggle"):
        raise ValueError(f"build_system: event must be 'alter' or 'toggle', got {event!r}")
    if np.any(model.n_q != 0.0):
        raise ValueError("build_system: GENCLS has a constant EMF; the model needs n_q = 0")
    feeder, prm = model.feeder, model.params
    pq_cfg = {"pq2z": 0, "p2p": 1.0, "p2i": 0.0, "p2z": 0.0, "q2q": 1.0, "q2i": 0.0, "q2z": 0.0}
    pq_cfg.update(pq_config or {})
    tds_cfg = {"tf": tf_s, "tstep": h_s, "fixt": 1, "shrinkt": 0, "tol": tol, "no_tqdm": 1,
               "criteria": 0}
    ss = andes.System(default_config=True, no_output=True)
    for section, values in ((ss.PQ.config, pq_cfg), (ss.TDS.config, tds_cfg)):
        for key, value in values.items():
            setattr(section, key, value)
    sn, n_bus = feeder.sn_mva, feeder.n_bus
    for b in range(n_bus):
        ss.add("Bus", {"idx": b, "name": f"bus{b}", "Vn": vn_kv})
    ybus = feeder.ybus
    for i in range(n_bus):
        for j in range(i + 1, n_bus):
            if ybus[i, j] != 0:
                z = -1.0 / ybus[i, j]
                ss.add("Line", {"bus1": i, "bus2": j, "Sn": sn, "Vn1": vn_kv, "Vn2": vn_kv,
                                "r": z.real, "x": z.imag})
        y_sh = ybus[i].sum()
        if abs(y_sh) > 1e-12:
            ss.add("Shunt", {"bus": i, "Sn": sn, "Vn": vn_kv, "g": y_sh.real, "b": y_sh.imag})
    loaded = np.flatnonzero((p_load_mw != 0) | (q_load_mvar != 0) | (p_step_mw != 0))
    for b in loaded:
        ss.add("PQ", {"idx": f"load{b}", "bus": int(b), "Vn": vn_kv,
                      "p0": p_load_mw[b] / SYSTEM_MVA, "q0": q_load_mvar[b] / SYSTEM_MVA})
        if p_step_mw[b] == 0:
            continue
        if event == "alter":
            ss.add("Alter", {"t": t_step_s, "model": "PQ", "dev": f"load{b}", "src": "Ppf",
                             "method": "=", "amount": (p_load_mw[b] + p_step_mw[b]) / SYSTEM_MVA})
        else:  # a second, initially disconnected load, connected at t_step_s
            ss.add("PQ", {"idx": f"step{b}", "bus": int(b), "Vn": vn_kv, "u": 0,
                          "p0": p_step_mw[b] / SYSTEM_MVA, "q0": 0.0})
            ss.add("Toggle", {"t": t_step_s, "model": "PQ", "dev": f"step{b}"})
    for g, dg in enumerate(model.gfl_dg):
        ss.add("PQ", {"idx": f"gfl{g}", "bus": int(feeder.dg_bus[dg]), "Vn": vn_kv,
                      "p0": -out0.p_dg_mw[0, dg] / SYSTEM_MVA,
                      "q0": -out0.q_dg_mvar[0, dg] / SYSTEM_MVA})
    for g, dg in enumerate(model.gfm_dg):
        bus = int(feeder.dg_bus[dg])
        s_n = prm.x_c_pu * sn / float(model.x_c[g])  # the DG's rating (MVA)
        static = {"idx": f"sg{g}", "bus": bus, "Sn": s_n, "Vn": vn_kv,
                  "v0": float(out0.vm_pu[0, bus]), "p0": float(out0.p_dg_mw[0, dg]) / SYSTEM_MVA}
        if g == model.reference:
            ss.add("Slack", {**static, "a0": math.radians(float(out0.va_degree[0, bus]))})
        else:
            ss.add("PV", static)
        m, d = gencls_params(float(model.m_p[g]), prm.tau_f_s, s_n, f_n_hz)
        ss.add("GENCLS", {"idx": f"gfm{g}", "bus": bus, "gen": f"sg{g}", "Sn": s_n, "Vn": vn_kv,
                          "fn": f_n_hz, "M": m, "D": d, "xd1": prm.x_c_pu, "ra": 0.0})
    if event_eps_s is not None:
        store = type(ss).store_switch_times
        ss.store_switch_times = types.MethodType(
            lambda self, models, eps=event_eps_s: store(self, models, eps=eps), ss)
    ss.setup()
    ss.PFlow.config.tol = 1e-12
    ss.PFlow.run()
    if not ss.PFlow.converged:
        raise RuntimeError("ANDES power flow did not converge")
    return ss


def run_tds(ss, f_n_hz: float = 60.0) -> AndesResult:
    """Run ``ss``'s time-domain simulation and collect each GFM's trajectories."""
    start = time.perf_counter()
    ss.TDS.run()
    wall = time.perf_counter() - start
    ts = ss.dae.ts
    gen = ss.GENCLS
    omega = ts.x[:, gen.omega.a]
    sb = ss.config.mva
    return AndesResult(
        t_s=np.asarray(ts.t), freq_gfm_hz=(omega - 1.0) * f_n_hz,
        p_gfm_mw=ts.y[:, gen.Pe.a] * sb, q_gfm_mvar=ts.y[:, gen.Qe.a] * sb,
        vm_pu=ts.y[:, ss.Bus.v.a], wall_s=wall, exit_code=int(ss.exit_code),
        busted=bool(ss.TDS.busted))


# --- the cross-check case: ours and ANDES's side by side ---------------------------------------


@dataclass
class Case:
    """Our model at its equilibrium and the load step of one case (arrays (1, .) as in dyn)."""

    model: DynamicModel
    state: dyn.DynamicsState
    out0: DynamicsOutput
    p_load: np.ndarray
    q_load: np.ndarray
    p_set: np.ndarray
    q_set: np.ndarray
    step: np.ndarray  # (n_bus,) MW added at T_STEP_S
    cfg: ScenarioConfig  # the scenario the model was built from (at its dt)


def prepare_case(cfg: ScenarioConfig, feeder: FeederModel, step_mw: np.ndarray,
                 params: DynamicsParams | None = None) -> Case:
    """Our model of ``cfg`` on ``feeder`` with n_q = 0 (constant EMF, as GENCLS; ``params``:
    default one sub-step per ``cfg.dt_s``), at the equilibrium of the table setpoints whose GFM
    P_set is then moved onto the equilibrium P_m (so the start has omega = 1 everywhere), with
    the load step ``step_mw`` (n_bus,)."""
    model = dyn.build_dynamics(cfg, params or DynamicsParams(substeps=1), feeder)
    model = dataclasses.replace(model, n_q=np.zeros(model.n_gfm))
    pl, ql = feeder.base_p_load_mw[None], feeder.base_q_load_mvar[None]
    ps = np.array([[dg.p_mw for dg in cfg.dgs]])
    qs = np.array([[dg.q_mvar for dg in cfg.dgs]])
    state, _ = dyn.initialise(model, pl, ql, ps, qs)
    ps[0, model.gfm_dg] = state.p_m_mw[0]
    state, out0 = dyn.initialise(model, pl, ql, ps, qs)
    if not (out0.converged.all() and np.abs(out0.freq_gfm_hz).max() < 1e-9):
        raise RuntimeError("prepare_case: no equilibrium at omega = 1")
    return Case(model, state, out0, pl, ql, ps, qs, step_mw, cfg)


def feeder_case(cfg: ScenarioConfig | None = None, h_s: float = H_S) -> Case:
    """The 33-bus cross-check case: ``cfg`` (default the packaged islanded case33bw scenario;
    it must be islanded) at dt = ``h_s`` (one RK4 step per call), the GFLs held, a ``STEP_MW``
    load step spread over the load buses by base share."""
    cfg = dataclasses.replace(cfg or load_config("islanded"), dt_s=h_s)
    feeder = build_feeder(cfg)
    return prepare_case(cfg, feeder, feeder.base_p_load_mw * STEP_MW / feeder.base_p_load_mw.sum())


def with_dt(case: Case, dt_s: float, params: DynamicsParams | None = None) -> Case:
    """``case`` with our model rebuilt at ``dt_s`` (``params``: default ``DynamicsParams()``,
    the default scheme, RK4 with one step per call), same equilibrium, same step."""
    cfg = dataclasses.replace(case.cfg, dt_s=dt_s)
    model = dyn.build_dynamics(cfg, params or DynamicsParams(), case.model.feeder)
    return dataclasses.replace(case, model=dataclasses.replace(model, n_q=np.zeros(model.n_gfm)),
                               cfg=cfg)


class OursRun(NamedTuple):
    """Our run of a case (one row per ``dyn.step`` call, at its end time)."""

    t_s: np.ndarray  # (n,)
    p_gfm_mw: np.ndarray  # (n, n_gfm)
    q_gfm_mvar: np.ndarray  # (n, n_gfm)
    freq_gfm_hz: np.ndarray  # (n, n_gfm)
    freq_coi_hz: np.ndarray  # (n,)
    wall_s: float  # the step loop alone


def run_ours(case: Case, t_end_s: float = T_END_S) -> OursRun:
    """``dyn.step`` from the equilibrium to ``t_end_s``, the load stepped at ``T_STEP_S``."""
    model, dt = case.model, case.model.dt_s
    n = round(t_end_s / dt)
    st, rows = case.state, []
    start = time.perf_counter()
    for k in range(n):
        load = case.p_load + (case.step if k * dt >= T_STEP_S - 1e-12 else 0.0)
        st, o = dyn.step(model, st, load, case.q_load, case.p_set, case.q_set)
        rows.append((o.p_dg_mw[0, model.gfm_dg], o.q_dg_mvar[0, model.gfm_dg],
                     o.freq_gfm_hz[0], o.freq_dev_hz[0]))
    wall = time.perf_counter() - start
    p, q, f, coi = (np.array(c) for c in zip(*rows, strict=True))
    return OursRun(np.arange(1, n + 1) * dt, p, q, f, coi, wall)


def run_andes(case: Case, t_end_s: float = T_END_S, h_s: float = H_S, **kwargs) -> AndesResult:
    """ANDES's run of ``case`` (:func:`build_system`, then :func:`run_tds`; ``kwargs`` go to
    :func:`build_system`). Needs andes."""
    ss = build_system(case.model, case.out0, case.p_load[0], case.q_load[0], case.step,
                      t_step_s=T_STEP_S, tf_s=t_end_s, h_s=h_s, **kwargs)
    return run_tds(ss)


@dataclass
class Timing:
    """Wall times (s) of the same run of a case, each the best of ``repeats``.

    Attributes:
        andes_s: ANDES's ``TDS.run`` alone (which includes its TDS initialisation; a fresh system
            each time; not its build or power flow).
        ours_s: our ``dyn.step`` loop at the case's dt (= ANDES's h).
        ours_default_s: the same at the default dt = 10 ms (None if not asked).
        andes_build_s: ANDES's build + power flow (best of ``repeats``; not in ``andes_s``).
        andes_points: ANDES's time points (its steps plus the event bracket's).
    """

    andes_s: float
    ours_s: float
    ours_default_s: float | None
    andes_build_s: float
    andes_points: int


def timing(case: Case, repeats: int = 3, t_end_s: float = T_END_S,
           default_dt_s: float | None = 0.01) -> Timing:
    """Time ANDES against ours on ``case`` over ``t_end_s``, side by side, best of ``repeats``:
    ANDES's ``TDS.run`` (its TDS initialisation and the fixed-step trapezoid run at the case's
    h; each repeat on a freshly built, power-flow-solved system, the build not timed) against
    our ``dyn.step`` calls at dt = h (after a compiling warm-up), and, if ``default_dt_s``, at
    that dt (default scheme). The garbage collector is off during the runs (collected before),
    as ``timeit`` does, so that neither side pays for the caller's heap. ANDES's logger is set
    to errors only (it logs every Alter at INFO). Needs andes; raises RuntimeError if its run
    is not clean."""
    import andes

    andes.config_logger(stream_level=40)
    gc.collect()
    gc_was_on = gc.isenabled()
    gc.disable()
    try:
        return _timing(case, repeats, t_end_s, default_dt_s)
    finally:
        if gc_was_on:
            gc.enable()


def _timing(case: Case, repeats: int, t_end_s: float, default_dt_s: float | None) -> Timing:
    """:func:`timing`'s runs, interleaved (ours, ours at the default dt, ANDES; ``repeats``
    rounds), so that a change of the machine's load hits every side alike."""
    case_d = None if default_dt_s is None else with_dt(case, default_dt_s)
    for c in (case, case_d):
        if c is not None:
            run_ours(c, t_end_s=10 * c.model.dt_s)  # compiled
    ours = andes_s = build_s = math.inf
    ours_default = None if case_d is None else math.inf
    points = 0
    for _ in range(repeats):
        ours = min(ours, run_ours(case, t_end_s).wall_s)
        if case_d is not None:
            ours_default = min(ours_default, run_ours(case_d, t_end_s).wall_s)
        start = time.perf_counter()
        ss = build_system(case.model, case.out0, case.p_load[0], case.q_load[0], case.step,
                          t_step_s=T_STEP_S, tf_s=t_end_s, h_s=case.model.dt_s)
        build_s = min(build_s, time.perf_counter() - start)
        res = run_tds(ss)
        if res.exit_code != 0 or res.busted:
            raise RuntimeError("timing: ANDES's time-domain run failed")
        andes_s, points = min(andes_s, res.wall_s), len(res.t_s)
    return Timing(andes_s, ours, ours_default, build_s, points)
