"""The scenario's schema: frozen dataclasses, each field's allowed values declared beside it, and
the rules across fields.

Every value a scenario can set lives here, so that the physics, the protocol and the cyber layer
read one object. A field's range is a :mod:`rhpc_env.config.fields` rule beside it
(``droop_p_hz_per_mw: float = ranged(0.5, Float(0, low_open=True))``); :func:`validate` checks
them all (:func:`~rhpc_env.config.fields.check`, naming the field by its path,
``dgs[1].droop_p_hz_per_mw``), then the rules across fields below (limits in order, one DG per
bus, the GFMs, the ramp's times, the f-local bound, a dynamic model's sub-step, the
communication graph's assumptions through :func:`build_graph`), each refused in the same format
(:func:`rhpc_env.errors.refuse`)::

    dgs[1].p_min_mw must be < p_max_mw = 0.3, got float 0.5

:func:`rhpc_env.config.load_config` builds these classes from YAML and validates them;
:meth:`ScenarioConfig.replace` validates its copy. Nothing downstream re-validates.

Conventions: powers in MW / MVAr, voltages in pu, times in seconds, buses 0-based as in
pandapower's ``case33bw``. An absent limit (``null`` in YAML) means unbounded.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from rhpc_env.config.fields import Bool, Each, Float, Int, OneOf, Str, ranged
from rhpc_env.config.fields import check as check_fields
from rhpc_env.config.files import YAML_SUFFIXES, packaged_names
from rhpc_env.cyber.graph import CommGraph, comm_graph
from rhpc_env.errors import refuse

N_BUS_CASE33BW = 33

MAX_EPISODE_STEPS = 1_000_000
"""Longest episode (2.8 h at 10 ms): an episode's random draws (delays, losses, the load path)
are sampled at reset, about 0.5 kB a step per microgrid (1 kB with the attacker's twin)."""

Mode = Literal["islanded", "grid_connected"]
Physics = Literal["quasi_static", "dynamic"]
DGKind = Literal["gfm", "gfl"]
TertiaryMethod = Literal["table", "opf"]
LoadProfileKind = Literal["ramp", "ou", "ramp+ou", "csv", "none"]
ProtocolName = Literal["rhpc", "traditional", "wmsr", "median"]
PredictorKind = Literal["hold", "lstm"]
GflX = Literal["commanded", "measured"]
Scheme = Literal["heun", "rk4"]

POSITIVE = Float(0, low_open=True)
"""A finite number > 0."""


@dataclass(frozen=True)
class DGConfig:
    """One distributed generator: its tertiary setpoints (the normalisation base) and limits.

    ``p_mw``/``q_mvar`` are the paper's P_DG,i / Q_DG,i; the limits bound the physical output
    (GFL units are clipped to them; GFM units are unbounded by default, as in the paper).
    ``droop_p_hz_per_mw`` (m_p) and ``droop_q_pu_per_mvar`` (n_q) set how a GFM shares the
    islanded mismatch: weights proportional to 1/m_p and 1/n_q.
    """

    name: str = ranged(rule=Str())
    kind: DGKind = ranged(rule=OneOf(DGKind))
    bus: int = ranged(rule=Int(0, N_BUS_CASE33BW - 1))
    p_mw: float = ranged(rule=Float())
    q_mvar: float = ranged(rule=Float())
    p_min_mw: float | None = ranged(None, Float(optional=True))
    p_max_mw: float | None = ranged(None, Float(optional=True))
    q_min_mvar: float | None = ranged(None, Float(optional=True))
    q_max_mvar: float | None = ranged(None, Float(optional=True))
    droop_p_hz_per_mw: float = ranged(0.5, POSITIVE)
    droop_q_pu_per_mvar: float = ranged(0.05, POSITIVE)
    cost_c1_per_mwh: float = ranged(20.0, Float(0))
    cost_c2_per_mw2h: float = ranged(10.0, Float(0))

    @property
    def p_limits(self) -> tuple[float, float]:
        """(min, max) active power in MW, +-inf where unbounded."""
        return _limit(self.p_min_mw, -math.inf), _limit(self.p_max_mw, math.inf)

    @property
    def q_limits(self) -> tuple[float, float]:
        """(min, max) reactive power in MVAr, +-inf where unbounded."""
        return _limit(self.q_min_mvar, -math.inf), _limit(self.q_max_mvar, math.inf)


def _limit(value: float | None, default: float) -> float:
    return default if value is None else float(value)


@dataclass(frozen=True)
class NetworkConfig:
    """The feeder: case33bw, its forecast load scale and the voltage set by the reference source."""

    load_scale: float = ranged(1.0, POSITIVE)
    slack_vm_pu: float = ranged(1.0, Float(0.9, 1.1))


@dataclass(frozen=True)
class TertiaryConfig:
    """Tertiary dispatch: ``table`` (the paper's setpoints) or ``opf`` (pandapower ``runopp``),
    run once per scenario at the forecast load: the tertiary time scale t_l (minutes) is far
    longer than a 10 s episode, so the setpoints are constant within it.
    """

    method: TertiaryMethod = ranged("table", OneOf(TertiaryMethod))


@dataclass(frozen=True)
class RampConfig:
    """Piecewise-linear total load fluctuation: breakpoints (t_s, dP_MW, dQ_MVAr), held after."""

    points: tuple[tuple[float, float, float], ...] = ranged(((0.0, 0.0, 0.0),),
                                                             Each(Each(Float())))


@dataclass(frozen=True)
class OUConfig:
    """Ornstein-Uhlenbeck fluctuation dX = -theta X dt + sigma dW, each step's change clipped.

    The clip is Assumption 1's bound on the load rate: |dP_L(k+1) - dP_L(k)| <= max_step.
    """

    theta_per_s: float = ranged(1.0, POSITIVE)
    sigma_p_mw: float = ranged(0.1, Float(0))
    sigma_q_mvar: float = ranged(0.05, Float(0))
    max_step_p_mw: float = ranged(0.01, POSITIVE)
    max_step_q_mvar: float = ranged(0.005, POSITIVE)


@dataclass(frozen=True)
class LoadConfig:
    """The load fluctuation Delta P_L(k), Delta Q_L(k) on top of the forecast base load.

    ``profile``: ``ramp`` (deterministic breakpoints), ``ou`` (stochastic), ``ramp+ou`` (both
    summed), ``csv`` (columns t_s, dp_mw, dq_mvar, interpolated) or ``none``. The fluctuation is
    spread over the load buses in proportion to their base load.
    """

    profile: LoadProfileKind = ranged("ramp", OneOf(LoadProfileKind))
    ramp: RampConfig = field(default_factory=RampConfig)
    ou: OUConfig = field(default_factory=OUConfig)
    csv_path: str | None = ranged(None, Str(optional=True))


@dataclass(frozen=True)
class PowerFlowConfig:
    """Fixed-point AC power flow: tolerance on the voltage update (pu) and the iteration cap."""

    tol_pu: float = ranged(1e-9, Float(0, 1e-4, low_open=True))
    max_iter: int = ranged(60, Int(1, 10_000))


@dataclass(frozen=True)
class AttentionConfig:
    """Multi-scale attention (eq. attention_weight): scales s = 1 (instantaneous), 2 (moving average
    over ``window`` past samples), 3 (exponential average with ``gamma``), sensitivities ``sigma``.

    ``renormalise``: a GFM's softmax runs over its active neighbours only (the weights still sum
    to one); False keeps the paper's literal form (softmax over all, then times A^ac) for ablation.
    ``enabled: false`` gives plain averaging (uniform weights), the unprotected baseline.
    """

    enabled: bool = ranged(True, Bool())
    window: int = ranged(10, Int(1, 1000))
    gamma: float = ranged(0.1, Float(0, 1, low_open=True))
    sigma: tuple[float, float, float] = ranged((2.0, 2.0, 2.0), Each(Float(0)))
    renormalise: bool = ranged(True, Bool())


@dataclass(frozen=True)
class ControlConfig:
    """Secondary control (the defender).

    ``protocol``: ``rhpc`` (projection + activation, eqs. ctrl_gfl/ctrl_gfm), ``traditional``
    (no projection, no activation: GFL setpoints integrate the consensus error and wind up),
    ``wmsr`` (W-MSR with ``wmsr_f`` values trimmed above and below; an F that the graph cannot
    carry is an error or a warning, :func:`rhpc_env.cyber.graph.check_wmsr`) and ``median``,
    the last two with RHPC's projection and activation. ``c`` is the step size (default 0.05:
    the consensus settles to 2 % in 0.9 s, several times the primary layer's 0.2 s;
    train/timescales.py),
    ``pinning_gain`` the b_i of the pinned GFMs (``pinned``: DG names, default every GFM).
    ``boundary_tol`` is the activation's tolerance for "on the boundary of X_j". ``predictor``
    fills lost packets. ``gfl_lag_s`` is an optional first-order lag of the GFL output (0: output
    = clipped setpoint).

    ``gfl_x`` (``physics: dynamic`` only): what a GFL's x is, ``commanded`` (default, DESIGN.md
    2b: its commanded increment s, so the traditional rule's integrator error closes on its own
    state and its wind-up stops at the neighbours' value) or ``measured`` (its lagged, clipped
    output's increment, the quasi-static model's x: the traditional rule's error against a
    saturated output never closes and its setpoint winds up without bound).
    """

    protocol: ProtocolName = ranged("rhpc", OneOf(ProtocolName))
    c: float = ranged(0.05, Float(0, 1, low_open=True))
    pinning_gain: float = ranged(1.0, Float(0))
    pinned: tuple[str, ...] | None = ranged(None, Each(Str(), optional=True))
    boundary_tol: float = ranged(1e-6, Float(0, 0.1, low_open=True, high_open=True))
    wmsr_f: int = ranged(1, Int(0))
    predictor: PredictorKind = ranged("lstm", OneOf(PredictorKind))
    gfl_lag_s: float = ranged(0.0, Float(0))
    gfl_x: GflX = ranged("commanded", OneOf(GflX))
    attention: AttentionConfig = field(default_factory=AttentionConfig)


@dataclass(frozen=True)
class FDIConfig:
    """False-data injection: at most ``f`` compromised incoming links per node.

    ``links``: fixed compromised links as (sender, receiver) DG names; null draws ``per_node``
    (<= f) incoming links of every DG at reset from the episode's generator. ``attack`` names a
    scripted attack in ``configs/attacks/`` (null: no scripted attack), active from ``start_s``.
    """

    f: int = ranged(1, Int(0))
    links: tuple[tuple[str, str], ...] | None = ranged(None, Each(Each(Str()), optional=True))
    per_node: int = ranged(1, Int(0))
    attack: str | None = ranged(None, Str(optional=True))
    start_s: float = ranged(2.0, Float(0))


@dataclass(frozen=True)
class DetectorConfig:
    """Detectors on the residual r = received - predicted, normalised by ``residual_std``.

    chi-square: alarm when sum_m (r_m / std_m)^2 > ``chi2_threshold`` (2 dof). CUSUM:
    g <- max(0, g + |r| / std - ``cusum_drift``), alarm when g > ``cusum_threshold``. Attention:
    alarm when a link's weight stays under ``attention_threshold`` for ``attention_steps`` steps.
    """

    residual_std: tuple[float, float] = ranged((0.01, 0.01), Each(POSITIVE))
    chi2_threshold: float = ranged(13.8, POSITIVE)
    cusum_drift: float = ranged(1.5, Float(0))
    cusum_threshold: float = ranged(20.0, POSITIVE)
    attention_threshold: float = ranged(0.02, Float(0, 1, high_open=True))
    attention_steps: int = ranged(20, Int(1))


@dataclass(frozen=True)
class CommConfig:
    """Communication graph and channel faults.

    ``edges``: DG-name pairs, undirected unless ``directed`` (then (sender, receiver)). SCADA
    (node 0) links to the pinned GFMs. Each step a link's delay is drawn from
    [0, ``tau_max_s``] (whole steps) and its packet is lost with probability ``loss_prob``;
    a receiver keeps the freshest packet it has.
    """

    edges: tuple[tuple[str, str], ...] = ranged((
        ("DG1", "DG2"), ("DG2", "DG3"), ("DG3", "DG4"), ("DG4", "DG5"), ("DG5", "DG1"),
        ("DG1", "DG3"), ("DG2", "DG4"), ("DG3", "DG5"), ("DG1", "DG4"),
    ), Each(Each(Str())))
    directed: bool = ranged(False, Bool())
    tau_max_s: float = ranged(0.02, Float(0))
    loss_prob: float = ranged(0.1, Float(0, 1, high_open=True))
    pcc_loss_prob: float = ranged(0.0, Float(0, 1))


@dataclass(frozen=True)
class DynamicsParams:
    """Parameters of the primary dynamics (``physics: dynamic``, :mod:`rhpc_env.grid.dynamics`),
    validated on construction (:class:`ConfigError` naming ``dynamics.<field>``).

    Defined here, not in the dynamics module, so that the config can hold it without importing
    the grid modules (which import the config); ``rhpc_env.grid.dynamics`` re-exports it.

    Attributes:
        tau_f_s: GFM power-filter time constant tau_f (s), (0, 1]. Default 0.05 s, inside the
            10-100 ms of the droop literature (the power-measurement low-pass filter of Pogaku,
            Prodanovic and Green 2007, corner of a few Hz; DESIGN.md 2b); it sets the VSM
            inertia M = tau_f / m_p (D'Arco and Suul 2014).
        tau_gfl_s: GFL inner-loop time constant tau_gfl (s), (0, 1]. Default 0.05 s: a
            grid-feeding unit's power loop tracking its reference (Rocabert et al. 2012,
            grid-feeding converters) at the GFM filter's bandwidth, so that the primary layer
            settles in 0.2 s, 4.6 times faster than the secondary (train/timescales.py; DESIGN.md
            2b's 0.1 s put the primary's 2 % settling at 0.39 s). Under
            ``physics: dynamic`` this is the GFL lag (``control.gfl_lag_s`` must then be 0).
        x_c_pu: GFM coupling reactance X_c (pu on the DG's rating |P_DG + j Q_DG|), (0, 1].
            Default 0.05 pu, the low end of the 0.05-0.15 pu usually assumed for an inverter's
            output filter plus coupling transformer; DESIGN.md 2b's estimate of the swing mode
            (near 5 Hz, damping ratio near 0.3, with m_p = 0.5 Hz/MW and tau_f = 0.05 s) is for
            this value (measured: 4.9 Hz, 0.30).
        substeps: sub-steps per secondary step, [1, 1000]. Default 1: h = dt = 10 ms with
            ``rk4``, whose 2 s load-step trajectory is then within 2.6e-6 (MW, MVAr, pu, rad, Hz;
            1.2e-4 of the peak deviation) of h = 0.1 ms, inside the 1e-3 of the peak chosen as
            the tolerance (Heun needs substeps 5 for 8.6e-4; table in rhpc_env.grid.dynamics).
            h = dt / substeps must be <= H_BOUND[scheme] times tau_f and tau_gfl
            (:meth:`check_step`).
        current_limit_pu: optional cap on a GFM's |I| as a multiple of its rated current,
            (0, 10]; None (default): unlimited.
        scheme: the explicit Runge-Kutta integrator of the sub-steps: ``rk4`` (default, the
            classical fourth-order method, 4 network solves per sub-step) or ``heun``
            (explicit trapezoid, order 2, 2 solves).
    """

    tau_f_s: float = ranged(0.05, Float(0, 1, low_open=True))
    tau_gfl_s: float = ranged(0.05, Float(0, 1, low_open=True))
    x_c_pu: float = ranged(0.05, Float(0, 1, low_open=True))
    substeps: int = ranged(1, Int(1, 1000))
    current_limit_pu: float | None = ranged(None, Float(0, 10, low_open=True, optional=True))
    scheme: Scheme = ranged("rk4", OneOf(Scheme))

    H_BOUND = {"heun": 0.1, "rk4": 0.2}  # not a field (no annotation)
    """The largest sub-step h per scheme, as a fraction of tau_f and tau_gfl (check_step)."""

    def __post_init__(self) -> None:
        check_fields(self, "dynamics")

    def check_step(self, dt_s: float) -> None:
        """The sub-step h = dt / substeps must be <= b tau_f and <= b tau_gfl, b =
        ``H_BOUND[scheme]`` (else a ConfigError naming ``dynamics.substeps``).

        Why: on the default feeder the Jacobian's eigenvalues are the Q-V loop -37 /s, the swing
        -9.7 +- 31 j /s (4.9 Hz), the filters -1 / tau_f = -20 /s and the GFL lags -10 /s; the
        fastest, |lambda| = 37 /s, is 1.85 / tau_f. b = 0.2 with rk4 gives |lambda h| <= 0.37,
        7.5x inside RK4's stability boundary (2.78 on the real axis, 2.83 on the imaginary),
        with a per-step relative error |lambda h|^5 / 120 = 6e-5 on that mode; b = 0.1 with
        Heun gives |lambda h| <= 0.18 (its boundary: 2 real, and the imaginary axis only
        marginally, so it needs the damping). Either keeps a GFL lag a convex combination of
        its output and command (h <= tau_gfl), hence inside its limits."""
        h_s = dt_s / self.substeps
        bound = self.H_BOUND[self.scheme]
        for name in ("tau_f_s", "tau_gfl_s"):
            if h_s > bound * getattr(self, name):
                raise refuse(
                    "dynamics.substeps", f"large enough that h = dt / substeps <= {bound:g} "
                    f"{name} = {bound * getattr(self, name):g} s (scheme {self.scheme}, dt = "
                    f"{dt_s:g} s: h is {h_s:g} s; raise substeps)", self.substeps)


@dataclass(frozen=True)
class ScenarioConfig:
    """A whole scenario: operating mode, time base, network, DGs, dispatch, load and solver.

    ``physics``: ``dynamic`` (the default: the RMS model of DESIGN.md 2b with the ``dynamics``
    section, integrated inside each step) or ``quasi_static`` (one power flow per step, GFMs
    sharing the mismatch by droop at once; DESIGN.md 2). Under ``dynamic`` the GFL lag is
    ``dynamics.tau_gfl_s`` and ``control.gfl_lag_s`` (the quasi-static model's optional lag) must
    be 0.

    ``episode_steps``: default 1000 (10 s at dt = 10 ms). The packaged load ramps end at 4.5 s
    and under RHPC the all-DG P spread is below 0.01 from 5.5-7.9 s on (seeds 0-4, both physics,
    both modes; the secondary settles in 0.9 s, train/timescales.py), so an episode holds the
    attack from 2 s, the saturation, the load's return, the recovery and a settled tail of at
    least 2 s, four times the 0.5 s window that scores recovery.
    """

    mode: Mode = ranged(rule=OneOf(Mode))
    dgs: tuple[DGConfig, ...]
    dt_s: float = ranged(0.01, POSITIVE)
    episode_steps: int = ranged(1000, Int(1, MAX_EPISODE_STEPS))
    reference_gfm: str | None = ranged(None, Str(optional=True))
    min_base: float = ranged(0.01, POSITIVE)
    physics: Physics = ranged("dynamic", OneOf(Physics))
    dynamics: DynamicsParams = field(default_factory=DynamicsParams)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    tertiary: TertiaryConfig = field(default_factory=TertiaryConfig)
    load: LoadConfig = field(default_factory=LoadConfig)
    powerflow: PowerFlowConfig = field(default_factory=PowerFlowConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    comm: CommConfig = field(default_factory=CommConfig)
    fdi: FDIConfig = field(default_factory=FDIConfig)
    detectors: DetectorConfig = field(default_factory=DetectorConfig)

    @property
    def n_dg(self) -> int:
        return len(self.dgs)

    @property
    def islanded(self) -> bool:
        return self.mode == "islanded"

    @property
    def reference_index(self) -> int:
        """Index of the GFM whose bus is the islanded voltage and angle reference."""
        if self.reference_gfm is None:
            return next(i for i, dg in enumerate(self.dgs) if dg.kind == "gfm")
        return next(i for i, dg in enumerate(self.dgs) if dg.name == self.reference_gfm)

    def replace(self, **changes: Any) -> ScenarioConfig:
        """A validated copy with top-level fields replaced (:func:`validate`)."""
        new = dataclasses.replace(self, **changes)
        validate(new)
        return new




# --------------------------------------------------------------------------------------------
# Rules across fields.


def validate(cfg: ScenarioConfig) -> None:
    """Check every field's rule and every rule across fields of a scenario; the first refusal
    raises a :class:`~rhpc_env.errors.ConfigError` naming the field."""
    check_fields(cfg)
    _check_dgs(cfg)
    _check_load(cfg.load)
    _check_control(cfg)
    _check_physics(cfg)
    _check_fdi(cfg)
    if cfg.comm.tau_max_s > 100 * cfg.dt_s:
        raise refuse("comm.tau_max_s", f"a finite number in [0, {100 * cfg.dt_s:g}] (100 steps)",
                     cfg.comm.tau_max_s)
    build_graph(cfg)  # edges naming DGs, Assumption 2, one component, W-MSR's F


def _check_dgs(cfg: ScenarioConfig) -> None:
    """At least one DG and one GFM; each DG's base, limits, name and bus (one DG per bus, the PCC
    bus 0 only when islanded); finite limits for a GFL; the reference GFM."""
    if not cfg.dgs:
        raise refuse("dgs", "a list of at least one DG", cfg.dgs)
    seen_bus: dict[int, str] = {}
    seen_name: set[str] = set()
    for i, dg in enumerate(cfg.dgs):
        path = f"dgs[{i}]"
        _check_dg(dg, path, cfg.min_base)
        if dg.name in seen_name:
            raise refuse(f"{path}.name", "a name no other DG has", dg.name)
        if dg.bus in seen_bus:
            raise refuse(f"{path}.bus", f"a bus no other DG holds (bus {dg.bus} holds "
                         f"{seen_bus[dg.bus]}; one DG per bus)", dg.bus)
        if dg.bus == 0 and not cfg.islanded:
            raise refuse(f"{path}.bus", f"in [1, {N_BUS_CASE33BW - 1}] in grid-connected mode "
                         "(bus 0 is the PCC)", dg.bus)
        seen_name.add(dg.name)
        seen_bus[dg.bus] = dg.name
    gfm = [dg.name for dg in cfg.dgs if dg.kind == "gfm"]
    if not gfm:
        raise refuse("dgs", "a list with at least one GFM unit (the voltage backbone)",
                     got=f"kinds {[dg.kind for dg in cfg.dgs]}")
    for i, dg in enumerate(cfg.dgs):
        for name in ("p_min_mw", "p_max_mw", "q_min_mvar", "q_max_mvar"):
            if dg.kind == "gfl" and getattr(dg, name) is None:
                raise refuse(f"dgs[{i}].{name}", "a finite number for a GFL unit (it needs "
                             "finite p_min_mw, p_max_mw, q_min_mvar and q_max_mvar)", None)
    if cfg.reference_gfm is not None and cfg.reference_gfm not in gfm:
        raise refuse("reference_gfm", f"the name of a GFM unit, one of {gfm}", cfg.reference_gfm)


def _check_dg(dg: DGConfig, path: str, min_base: float) -> None:
    """A DG's setpoints: each at least ``min_base`` in magnitude (the normalisation base), inside
    its limits, the limits in order."""
    for dim, unit, (lo, hi) in (("p", "mw", dg.p_limits), ("q", "mvar", dg.q_limits)):
        name = f"{dim}_{unit}"
        base = getattr(dg, name)
        if abs(base) < min_base:
            raise refuse(f"{path}.{name}", f"a number with |{name}| >= min_base = {min_base:g} "
                         "(it is the normalisation base)", base)
        if not lo < hi:
            raise refuse(f"{path}.{dim}_min_{unit}", f"< {dim}_max_{unit} = {hi:g}", lo)
        if not lo <= base <= hi:
            raise refuse(f"{path}.{name}", f"within its limits [{lo:g}, {hi:g}]", base)


def _check_load(load: LoadConfig) -> None:
    """At least one ramp breakpoint, at strictly increasing times from t >= 0; a CSV profile's
    file."""
    points = load.ramp.points
    if not points:
        raise refuse("load.ramp.points", "a list of at least one breakpoint", points)
    times = [p[0] for p in points]
    if any(b <= a for a, b in zip(times, times[1:], strict=False)):
        raise refuse("load.ramp.points", "breakpoints at strictly increasing times",
                     got=f"times {times}")
    if times[0] < 0:
        raise refuse("load.ramp.points[0][0]", "a time >= 0", times[0])
    if load.profile == "csv" and load.csv_path is None:
        raise refuse("load.csv_path", "a path to a CSV file when load.profile is 'csv'", None)


def _check_control(cfg: ScenarioConfig) -> None:
    """The pinned GFMs' gain (c b_i in [0, 1]) and names."""
    ctl = cfg.control
    if not ctl.c * ctl.pinning_gain <= 1:
        raise refuse("control.pinning_gain", f"at most 1 / c = {1 / ctl.c:g} (c * pinning_gain "
                     "must lie in [0, 1])", ctl.pinning_gain)
    gfm = [dg.name for dg in cfg.dgs if dg.kind == "gfm"]
    for i, name in enumerate(ctl.pinned or ()):
        if name not in gfm:
            raise refuse(f"control.pinned[{i}]", f"the name of a GFM unit, one of {gfm}", name)


def _check_physics(cfg: ScenarioConfig) -> None:
    """Under ``physics: dynamic``, the dynamics' sub-step and the one GFL lag."""
    if cfg.physics != "dynamic":
        return
    cfg.dynamics.check_step(cfg.dt_s)
    if cfg.control.gfl_lag_s != 0:
        raise refuse("control.gfl_lag_s", f"0 under physics: dynamic, whose GFL lag is "
                     f"dynamics.tau_gfl_s ({cfg.dynamics.tau_gfl_s:g} s)", cfg.control.gfl_lag_s)


def _check_fdi(cfg: ScenarioConfig) -> None:
    """The links drawn per node (at most f), the scripted attack's name, the fixed links (DG
    names, at most f into each receiver: the f-local model)."""
    fdi = cfg.fdi
    names = [dg.name for dg in cfg.dgs]
    if fdi.per_node > fdi.f:
        raise refuse("fdi.per_node", f"an integer in [0, f = {fdi.f}]", fdi.per_node)
    if fdi.attack is not None and Path(fdi.attack).suffix not in YAML_SUFFIXES:
        packaged = packaged_names("attacks")
        if fdi.attack not in packaged:
            raise refuse("fdi.attack", f"a packaged attack, one of {packaged}, or a path to a "
                         "YAML file", fdi.attack)
    senders: dict[str, set[str]] = {}
    for i, (src, dst) in enumerate(fdi.links or ()):
        if src not in names or dst not in names:
            raise refuse(f"fdi.links[{i}]", f"a pair of DG names, each one of {names}",
                         (src, dst))
        senders.setdefault(dst, set()).add(src)
    for dst, srcs in senders.items():
        if len(srcs) > fdi.f:
            raise refuse("fdi.links", f"at most f = {fdi.f} compromised links into each "
                         "receiver (the f-local model)",
                         got=f"{dst} with {len(srcs)} compromised links, from {sorted(srcs)}")


def build_graph(cfg: ScenarioConfig, check: bool = True) -> CommGraph:
    """The scenario's communication graph (:func:`rhpc_env.cyber.graph.comm_graph`); with
    ``check`` it must satisfy Assumption 2, be one component and carry W-MSR's F when
    ``control.protocol`` is ``wmsr``."""
    ctl = cfg.control
    return comm_graph(
        [dg.name for dg in cfg.dgs], [dg.kind == "gfm" for dg in cfg.dgs], cfg.comm.edges,
        directed=cfg.comm.directed, pinned=ctl.pinned,
        wmsr_f=ctl.wmsr_f if ctl.protocol == "wmsr" else None, check=check)


__all__ = [
    "MAX_EPISODE_STEPS",
    "N_BUS_CASE33BW",
    "AttentionConfig",
    "CommConfig",
    "ControlConfig",
    "DGConfig",
    "DetectorConfig",
    "DynamicsParams",
    "FDIConfig",
    "LoadConfig",
    "NetworkConfig",
    "OUConfig",
    "Physics",
    "PowerFlowConfig",
    "RampConfig",
    "ScenarioConfig",
    "TertiaryConfig",
    "build_graph",
    "validate",
]
