"""The paper's case studies, run on the batched core, and the figures they report.

``run_case(cfg, seeds)`` simulates one scenario for a batch of seeds and records the
trajectories; ``case_metrics`` turns them into the quantities of the paper's Section V
(error bands, GFM synchronisation, recovery overshoot, wind-up, detection);
``case_study_config`` sets a scenario up the way the paper's case studies are run: mixed faults
(delays up to 20 ms, packet loss alpha = 0.1, unbounded FDI from t = 2 s on randomly chosen links,
f = 1), with (``rhpc``) or without (``traditional``) the activation function.

Saturation, for the "active DGs" of the error band, is physical: a GFL whose clipped command
(what its inner loop is told to produce: under ``physics: quasi_static`` its output itself)
sits at a limit (within ``SAT_TOL_MW``) is saturated in that dimension. Under RHPC this is
exactly its activation flag; under the traditional rule (no activation) it is where its command
is clipped while its setpoint winds up. Both protocols are thus scored on the same set of units.
(Under ``physics: dynamic`` the output approaches the limit only exponentially, tau_gfl.)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from rhpc_env import metrics, sim
from rhpc_env.config import ScenarioConfig, load_config
from rhpc_env.cyber.attacks import first_attack_step

SAT_TOL_MW = 1e-6
RECOVERY_T_S = 4.0
END_WINDOW_S = 0.5  # the episode's last half second: has the sharing recovered after the ramps?
PAPER_ATTACK = "exponential"


def case_study_config(
    mode: str, protocol: str = "rhpc", attack: str | None = PAPER_ATTACK,
    physics: str | None = None,
) -> ScenarioConfig:
    """The packaged scenario with the paper's mixed faults and the chosen protocol (and
    ``physics``, default the scenario's)."""
    cfg = load_config(mode)
    control = dataclasses.replace(cfg.control, protocol=protocol)
    fdi = dataclasses.replace(cfg.fdi, attack=attack, start_s=2.0, f=1, per_node=1, links=None)
    comm = dataclasses.replace(cfg.comm, tau_max_s=0.02, loss_prob=0.1)
    return cfg.replace(control=control, fdi=fdi, comm=comm, physics=physics or cfg.physics)


@dataclass
class CaseRun:
    """Recorded trajectories of a batch of B seeds over T + 1 steps (batch-first arrays)."""

    cfg: ScenarioConfig
    params: sim.SimParams
    t: np.ndarray  # (T + 1,) s
    x: np.ndarray  # (B, T + 1, N, 2) measured standardized increments
    s: np.ndarray  # (B, T + 1, N, 2) controller state (commanded increments)
    ref: np.ndarray  # (B, T + 1, 2)
    p_mw: np.ndarray  # (B, T + 1, N) DG active power
    q_mvar: np.ndarray  # (B, T + 1, N)
    p_cmd_mw: np.ndarray  # (B, T + 1, N) the injections commanded (GFLs clipped, see SimState)
    q_cmd_mvar: np.ndarray  # (B, T + 1, N)
    p_pcc_mw: np.ndarray  # (B, T + 1)
    q_pcc_mvar: np.ndarray
    load_p_mw: np.ndarray  # (B, T + 1) total load fluctuation
    load_q_mvar: np.ndarray
    freq_hz: np.ndarray  # (B, T + 1) the system's deviation (COI islanded, 0 at the PCC)
    freq_gfm_hz: np.ndarray  # (B, T + 1, G) each GFM's deviation (quasi-static: the system's)
    alarms: np.ndarray  # (B, T + 1, N, N) any detector
    alarms_by: dict[str, np.ndarray]  # per detector (B, T + 1, N, N)
    weights: np.ndarray  # (B, T + 1, N, N) attention weights (softmax over all neighbours)
    compromised: np.ndarray  # (B, N, N)
    alive: np.ndarray  # (B,)
    recording: Any = None  # what ``run_case``'s ``recorder`` recorded (None without one)

    @property
    def saturated(self) -> np.ndarray:
        """(B, T + 1, N, 2) GFL command at a limit in P / Q (never for GFMs)."""
        p, lim_p, lim_q = self.p_cmd_mw, self.params.p_lim, self.params.q_lim
        at_p = (p <= lim_p[:, 0] + SAT_TOL_MW) | (p >= lim_p[:, 1] - SAT_TOL_MW)
        q = self.q_cmd_mvar
        at_q = (q <= lim_q[:, 0] + SAT_TOL_MW) | (q >= lim_q[:, 1] - SAT_TOL_MW)
        return np.stack([at_p, at_q], axis=-1) & ~self.params.feeder.is_gfm[:, None]

    @property
    def load_drop_s(self) -> float:
        """When the load starts to fall: the end of the ramp's last breakpoint at its peak P
        (grid-connected 4.0 s, islanded 3.5 s; NaN for a profile without ramp)."""
        return load_drop_s(self.cfg)

    @property
    def attack_start(self) -> int:
        """The first attacked step (:func:`rhpc_env.cyber.attacks.first_attack_step`)."""
        return first_attack_step(self.cfg.fdi.start_s, self.cfg.dt_s)


def load_drop_s(cfg: ScenarioConfig) -> float:
    """The time (s) of the ramp's last breakpoint at its largest Delta P_L (NaN without ramp)."""
    if "ramp" not in cfg.load.profile:
        return float("nan")
    points = np.asarray(cfg.load.ramp.points, dtype=float)
    return float(points[np.flatnonzero(points[:, 1] == points[:, 1].max())[-1], 0])


def run_case(
    cfg: ScenarioConfig, seeds: Sequence[int], predictor: str | None = None,
    sigma: np.ndarray | None = None,
    recorder: Callable[[sim.SimParams, sim.SimState], Any] | None = None,
) -> CaseRun:
    """Simulate ``cfg`` for each seed (one batch) over its episode and record everything.

    ``recorder(params, state)`` (e.g. :class:`rhpc_env.lab.stability.Recorder`) is built after the
    reset and given ``add(state, info, sigma)`` after every step; it is ``CaseRun.recording``."""
    params = sim.make_params(cfg, predictor=predictor)
    state = sim.reset(params, sim.rngs_from_seeds(seeds))
    extra = None if recorder is None else recorder(params, state)
    batch, n = len(seeds), cfg.n_dg
    rec: dict[str, list] = {k: [] for k in (
        "x", "s", "ref", "p", "q", "pc", "qc", "pp", "qp", "f", "fg", "alarms", "chi2", "cusum",
        "attention", "w")}
    n_gfm = int(params.feeder.is_gfm.sum())
    no_links = np.zeros((batch, n, n), dtype=bool)

    def record(st: sim.SimState, info: sim.StepInfo | None) -> None:
        g = st.grid
        rec["x"].append(st.x)
        rec["s"].append(st.s)
        rec["ref"].append(st.ref)
        rec["p"].append(g.p_dg_mw)
        rec["q"].append(g.q_dg_mvar)
        rec["pc"].append(st.p_out)
        rec["qc"].append(st.q_out)
        rec["pp"].append(g.p_pcc_mw)
        rec["qp"].append(g.q_pcc_mvar)
        rec["f"].append(g.freq_dev_hz)
        rec["fg"].append(np.repeat(g.freq_dev_hz[:, None], n_gfm, axis=1) if st.dyn_out is None
                         else st.dyn_out.freq_gfm_hz)
        for kind in ("chi2", "cusum", "attention"):
            rec[kind].append(no_links if info is None else info.alarms[kind])
        rec["alarms"].append(no_links if info is None else info.alarms["any"])
        rec["w"].append(np.where(params.graph.adj, 1.0, 0.0) / np.maximum(
            params.graph.adj.sum(-1, keepdims=True), 1) * np.ones((batch, 1, 1))
            if info is None else info.attention_weights)

    record(state, None)
    for _ in range(cfg.episode_steps):
        state, info = sim.step(params, state, sigma=sigma)
        record(state, info)
        if extra is not None:
            extra.add(state, info, sigma)
    arr = {k: np.stack(v, axis=1) for k, v in rec.items()}
    return CaseRun(
        cfg=cfg, params=params, t=np.arange(cfg.episode_steps + 1) * cfg.dt_s,
        x=arr["x"], s=arr["s"], ref=arr["ref"], p_mw=arr["p"], q_mvar=arr["q"],
        p_cmd_mw=arr["pc"], q_cmd_mvar=arr["qc"],
        p_pcc_mw=arr["pp"], q_pcc_mvar=arr["qp"],
        load_p_mw=state.load_path[:, :, 0], load_q_mvar=state.load_path[:, :, 1],
        freq_hz=arr["f"], freq_gfm_hz=arr["fg"], alarms=arr["alarms"],
        alarms_by={k: arr[k] for k in ("chi2", "cusum", "attention")}, weights=arr["w"],
        compromised=state.compromised, alive=state.alive, recording=extra,
    )


def case_metrics(run: CaseRun) -> dict[str, np.ndarray]:
    """Per-seed (B,) metrics of a case run, named as in the claims table."""
    active = ~run.saturated
    is_gfm = run.params.feeder.is_gfm
    gfl = ~is_gfm
    drop = run.load_drop_s
    after_drop = metrics.time_mask(run.t, drop if np.isfinite(drop) else None)
    out = {
        "band_p_active": metrics.error_band(run.x, active, dim=0),
        "band_q_active": metrics.error_band(run.x, active, dim=1),
        "band_p_all": metrics.error_band(run.x, None, dim=0),
        "band_q_all": metrics.error_band(run.x, None, dim=1),
        "band_p_all_end": metrics.error_band(
            run.x, None, dim=0, mask=metrics.time_mask(run.t, run.t[-1] - END_WINDOW_S)),
        "tracking_error": metrics.reference_tracking_error(run.x, run.ref, active),
        "gfm_sync_p": metrics.gfm_sync_error(run.x, is_gfm, dim=0),
        "gfm_sync_q": metrics.gfm_sync_error(run.x, is_gfm, dim=1),
        "overshoot_mw": metrics.recovery_overshoot(
            run.p_mw[..., is_gfm].sum(-1) + run.p_pcc_mw, run.t, t_recover=RECOVERY_T_S),
        "freq_dev_max_hz": metrics.frequency_deviation(run.freq_hz)[0],
        "gfm_freq_dev_max_hz": np.abs(run.freq_gfm_hz).max(axis=(1, 2)),
        "rocof_hz_per_s": metrics.rocof(run.freq_gfm_hz, run.cfg.dt_s),
        "gfl_state_max": np.abs(run.s[..., gfl, 0]).max(axis=(1, 2)),
        "gfl_state_violations": metrics.gfl_limit_violations(
            run.s, run.params.protocol.lo, run.params.protocol.hi, gfl, tol=1e-9),
        "gfl_output_violations": metrics.gfl_limit_violations(
            np.stack([run.p_mw, run.q_mvar], -1), np.stack(
                [run.params.p_lim[:, 0], run.params.q_lim[:, 0]], -1),
            np.stack([run.params.p_lim[:, 1], run.params.q_lim[:, 1]], -1), gfl, tol=1e-9),
        "gfm_p_min_mw": run.p_mw[..., is_gfm].min(axis=(1, 2)),
        "gfm_p_max_mw": run.p_mw[..., is_gfm].max(axis=(1, 2)),
        "gfm_p_min_after_drop_mw": run.p_mw[:, after_drop][..., is_gfm].min(axis=(1, 2)),
        "gfm_p_max_after_drop_mw": run.p_mw[:, after_drop][..., is_gfm].max(axis=(1, 2)),
        "detection_rate": metrics.detection_rate(run.alarms, run.compromised, run.attack_start),
        "false_alarm_rate": metrics.false_alarm_rate(
            run.alarms, run.compromised, run.params.graph.adj),
        "time_to_detect_s": metrics.time_to_detect(
            run.alarms, run.compromised, run.attack_start, run.cfg.dt_s)[1],
    }
    return out


def false_alarm_rates(run: CaseRun) -> dict[str, np.ndarray]:
    """(B,) alarms per link-step of each detector and of their union on an attack-free run."""
    adj = run.params.graph.adj
    rates = {k: metrics.false_alarm_rate(a, None, adj) for k, a in run.alarms_by.items()}
    rates["any"] = metrics.false_alarm_rate(run.alarms, None, adj)
    return rates
