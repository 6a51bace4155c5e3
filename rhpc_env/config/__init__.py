"""Scenario configuration: frozen dataclasses loaded from YAML and validated on load.

Every value a scenario can set lives here, so that the physics, the protocol and the cyber layer
read one object. :func:`load_config` builds the dataclasses from a YAML file (a packaged name such
as ``"islanded"`` or a path) and checks every field; a bad value raises :class:`ConfigError` naming
the field (``dgs[1].p_max_mw``) and the range it must lie in. Nothing downstream re-validates.

Conventions: powers in MW / MVAr, voltages in pu, times in seconds, buses 0-based as in
pandapower's ``case33bw``. An absent limit (``null`` in YAML) means unbounded.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal, Union

import yaml

from rhpc_env.cyber.graph import build_graph
from rhpc_env.errors import ConfigError

N_BUS_CASE33BW = 33

Physics = Literal["quasi_static", "dynamic"]

REMOVED_FIELDS = {
    "tertiary.period_steps": "removed (it was validated but never used): the tertiary dispatch "
                             "runs once, at the forecast load, its time scale being far longer "
                             "than an episode; delete the key",
}
"""Keys a scenario may no longer set, with what to do instead (a ConfigError names them)."""

MAX_EPISODE_STEPS = 1_000_000
"""Longest episode (2.8 h at 10 ms): an episode's random draws (delays, losses, the load path)
are sampled at reset, about 0.5 kB a step per microgrid (1 kB with the attacker's twin)."""


@dataclass(frozen=True)
class DGConfig:
    """One distributed generator: its tertiary setpoints (the normalisation base) and limits.

    ``p_mw``/``q_mvar`` are the paper's P_DG,i / Q_DG,i; the limits bound the physical output
    (GFL units are clipped to them; GFM units are unbounded by default, as in the paper).
    ``droop_p_hz_per_mw`` (m_p) and ``droop_q_pu_per_mvar`` (n_q) set how a GFM shares the
    islanded mismatch: weights proportional to 1/m_p and 1/n_q.
    """

    name: str
    kind: Literal["gfm", "gfl"]
    bus: int
    p_mw: float
    q_mvar: float
    p_min_mw: float | None = None
    p_max_mw: float | None = None
    q_min_mvar: float | None = None
    q_max_mvar: float | None = None
    droop_p_hz_per_mw: float = 0.5
    droop_q_pu_per_mvar: float = 0.05
    cost_c1_per_mwh: float = 20.0
    cost_c2_per_mw2h: float = 10.0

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

    load_scale: float = 1.0
    slack_vm_pu: float = 1.0


@dataclass(frozen=True)
class TertiaryConfig:
    """Tertiary dispatch: ``table`` (the paper's setpoints) or ``opf`` (pandapower ``runopp``),
    run once per scenario at the forecast load: the tertiary time scale t_l (minutes) is far
    longer than a 10 s episode, so the setpoints are constant within it.
    """

    method: Literal["table", "opf"] = "table"


@dataclass(frozen=True)
class RampConfig:
    """Piecewise-linear total load fluctuation: breakpoints (t_s, dP_MW, dQ_MVAr), held after."""

    points: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 0.0),)


@dataclass(frozen=True)
class OUConfig:
    """Ornstein-Uhlenbeck fluctuation dX = -theta X dt + sigma dW, each step's change clipped.

    The clip is Assumption 1's bound on the load rate: |dP_L(k+1) - dP_L(k)| <= max_step.
    """

    theta_per_s: float = 1.0
    sigma_p_mw: float = 0.1
    sigma_q_mvar: float = 0.05
    max_step_p_mw: float = 0.01
    max_step_q_mvar: float = 0.005


@dataclass(frozen=True)
class LoadConfig:
    """The load fluctuation Delta P_L(k), Delta Q_L(k) on top of the forecast base load.

    ``profile``: ``ramp`` (deterministic breakpoints), ``ou`` (stochastic), ``ramp+ou`` (both
    summed), ``csv`` (columns t_s, dp_mw, dq_mvar, interpolated) or ``none``. The fluctuation is
    spread over the load buses in proportion to their base load.
    """

    profile: Literal["ramp", "ou", "ramp+ou", "csv", "none"] = "ramp"
    ramp: RampConfig = field(default_factory=RampConfig)
    ou: OUConfig = field(default_factory=OUConfig)
    csv_path: str | None = None


@dataclass(frozen=True)
class PowerFlowConfig:
    """Fixed-point AC power flow: tolerance on the voltage update (pu) and the iteration cap."""

    tol_pu: float = 1e-9
    max_iter: int = 60


@dataclass(frozen=True)
class AttentionConfig:
    """Multi-scale attention (eq. attention_weight): scales s = 1 (instantaneous), 2 (moving average
    over ``window`` past samples), 3 (exponential average with ``gamma``), sensitivities ``sigma``.

    ``renormalise``: a GFM's softmax runs over its active neighbours only (the weights still sum
    to one); False keeps the paper's literal form (softmax over all, then times A^ac) for ablation.
    ``enabled: false`` gives plain averaging (uniform weights), the unprotected baseline.
    """

    enabled: bool = True
    window: int = 10
    gamma: float = 0.1
    sigma: tuple[float, float, float] = (2.0, 2.0, 2.0)
    renormalise: bool = True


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

    protocol: Literal["rhpc", "traditional", "wmsr", "median"] = "rhpc"
    c: float = 0.05
    pinning_gain: float = 1.0
    pinned: tuple[str, ...] | None = None
    boundary_tol: float = 1e-6
    wmsr_f: int = 1
    predictor: Literal["hold", "lstm"] = "lstm"
    gfl_lag_s: float = 0.0
    gfl_x: Literal["commanded", "measured"] = "commanded"
    attention: AttentionConfig = field(default_factory=AttentionConfig)


@dataclass(frozen=True)
class FDIConfig:
    """False-data injection: at most ``f`` compromised incoming links per node.

    ``links``: fixed compromised links as (sender, receiver) DG names; null draws ``per_node``
    (<= f) incoming links of every DG at reset from the episode's generator. ``attack`` names a
    scripted attack in ``configs/attacks/`` (null: no scripted attack), active from ``start_s``.
    """

    f: int = 1
    links: tuple[tuple[str, str], ...] | None = None
    per_node: int = 1
    attack: str | None = None
    start_s: float = 2.0


@dataclass(frozen=True)
class DetectorConfig:
    """Detectors on the residual r = received - predicted, normalised by ``residual_std``.

    chi-square: alarm when sum_m (r_m / std_m)^2 > ``chi2_threshold`` (2 dof). CUSUM:
    g <- max(0, g + |r| / std - ``cusum_drift``), alarm when g > ``cusum_threshold``. Attention:
    alarm when a link's weight stays under ``attention_threshold`` for ``attention_steps`` steps.
    """

    residual_std: tuple[float, float] = (0.01, 0.01)
    chi2_threshold: float = 13.8
    cusum_drift: float = 1.5
    cusum_threshold: float = 20.0
    attention_threshold: float = 0.02
    attention_steps: int = 20


@dataclass(frozen=True)
class CommConfig:
    """Communication graph and channel faults.

    ``edges``: DG-name pairs, undirected unless ``directed`` (then (sender, receiver)). SCADA
    (node 0) links to the pinned GFMs. Each step a link's delay is drawn from
    [0, ``tau_max_s``] (whole steps) and its packet is lost with probability ``loss_prob``;
    a receiver keeps the freshest packet it has.
    """

    edges: tuple[tuple[str, str], ...] = (
        ("DG1", "DG2"), ("DG2", "DG3"), ("DG3", "DG4"), ("DG4", "DG5"), ("DG5", "DG1"),
        ("DG1", "DG3"), ("DG2", "DG4"), ("DG3", "DG5"), ("DG1", "DG4"),
    )
    directed: bool = False
    tau_max_s: float = 0.02
    loss_prob: float = 0.1
    pcc_loss_prob: float = 0.0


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

    tau_f_s: float = 0.05
    tau_gfl_s: float = 0.05
    x_c_pu: float = 0.05
    substeps: int = 1
    current_limit_pu: float | None = None
    scheme: Literal["heun", "rk4"] = "rk4"

    H_BOUND = {"heun": 0.1, "rk4": 0.2}  # not a field (no annotation)
    """The largest sub-step h per scheme, as a fraction of tau_f and tau_gfl (check_step)."""

    def __post_init__(self) -> None:
        for name in ("tau_f_s", "tau_gfl_s", "x_c_pu"):
            _check_range(getattr(self, name), f"dynamics.{name}", 1.0)
        if isinstance(self.substeps, bool) or not isinstance(self.substeps, int) or not (
                1 <= self.substeps <= 1000):
            raise ConfigError(f"dynamics.substeps: allowed range is integers in [1, 1000], "
                              f"got {self.substeps!r}")
        if self.current_limit_pu is not None:
            _check_range(self.current_limit_pu, "dynamics.current_limit_pu", 10.0)
        if self.scheme not in ("heun", "rk4"):
            raise ConfigError(f"dynamics.scheme: allowed values are 'heun', 'rk4', got "
                              f"{self.scheme!r}")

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
                raise ConfigError(
                    f"dynamics.substeps: h = dt / substeps = {h_s:g} s must be <= {bound:g} "
                    f"{name} = {bound * getattr(self, name):g} s with scheme {self.scheme}; "
                    f"raise substeps")


def _check_range(value: object, path: str, upper: float) -> None:
    """``value`` must be a finite number in (0, upper]; else a ConfigError naming ``path``."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not (ok and math.isfinite(value) and 0.0 < value <= upper):
        raise ConfigError(f"{path}: allowed range is (0, {upper:g}], got {value!r}")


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

    mode: Literal["islanded", "grid_connected"]
    dgs: tuple[DGConfig, ...]
    dt_s: float = 0.01
    episode_steps: int = 1000
    reference_gfm: str | None = None
    min_base: float = 0.01
    physics: Physics = "dynamic"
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
        """A validated copy with top-level fields replaced."""
        new = dataclasses.replace(self, **changes)
        validate(new)
        return new


# --------------------------------------------------------------------------------------------
# Building dataclasses from plain YAML data, with type checks that name the field.


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def build_dataclass(tp: Any, value: Any, path: str = "") -> Any:
    """Convert YAML data to ``tp`` (a dataclass, scalar, Optional, Literal or tuple type)."""
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return build_dataclass(inner, value, path)
    if origin is Literal:
        allowed = typing.get_args(tp)
        if value not in allowed:
            raise ConfigError(f"{path}: got {value!r}, allowed values are {list(allowed)}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(build_dataclass(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{path}: expected a list of {len(args)} items, got {len(value)}")
        items = enumerate(zip(args, value, strict=True))
        return tuple(build_dataclass(a, v, f"{path}[{i}]") for i, (a, v) in items)
    if origin is dict:
        key_tp, value_tp = typing.get_args(tp)
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a mapping, got {type(value).__name__}")
        return {build_dataclass(key_tp, k, f"{path} key"): build_dataclass(value_tp, v,
                f"{path}[{k!r}]") for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{path or 'config'}: expected a mapping, got {type(value).__name__}")
        hints = typing.get_type_hints(tp)
        names = {f.name for f in dataclasses.fields(tp)}
        unknown = sorted(set(value) - names)
        for key in unknown:
            if _join(path, key) in REMOVED_FIELDS:
                raise ConfigError(f"{_join(path, key)}: {REMOVED_FIELDS[_join(path, key)]}")
        if unknown:
            raise ConfigError(
                f"{_join(path, unknown[0])}: unknown key; allowed keys are {sorted(names)}"
            )
        kwargs = {}
        for f in dataclasses.fields(tp):
            if f.name in value:
                kwargs[f.name] = build_dataclass(hints[f.name], value[f.name], _join(path, f.name))
            elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"{_join(path, f.name)}: required field is missing")
        return tp(**kwargs)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: expected a number, got {type(value).__name__} {value!r}")
        if math.isnan(value):
            raise ConfigError(f"{path}: expected a number, got NaN")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {type(value).__name__} {value!r}")
        return value
    if tp in (str, bool):
        if not isinstance(value, tp):
            raise ConfigError(
                f"{path}: expected {_type_name(tp)}, got {type(value).__name__} {value!r}"
            )
        return value
    raise TypeError(f"unsupported config type {tp!r} at {path}")  # programming error


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


# --------------------------------------------------------------------------------------------
# Semantic validation: ranges and cross-field rules.


def _check(ok: bool, path: str, message: str) -> None:
    if not ok:
        raise ConfigError(f"{path}: {message}")


def _check_positive(value: float, path: str) -> None:
    _check(math.isfinite(value) and value > 0, path, f"must be a finite number > 0, got {value}")


def _check_nonnegative(value: float, path: str) -> None:
    _check(math.isfinite(value) and value >= 0, path, f"must be a finite number >= 0, got {value}")


def _validate_dg(dg: DGConfig, path: str, min_base: float) -> None:
    _check(0 <= dg.bus < N_BUS_CASE33BW, f"{path}.bus",
           f"bus {dg.bus} is not in case33bw; allowed range is [0, {N_BUS_CASE33BW - 1}]")
    for name, base in (("p_mw", dg.p_mw), ("q_mvar", dg.q_mvar)):
        _check(math.isfinite(base) and abs(base) >= min_base, f"{path}.{name}",
               f"|{name}| must be >= min_base = {min_base} (it is the normalisation base), "
               f"got {base}")
    for dim, (lo, hi), base in (("p", dg.p_limits, dg.p_mw), ("q", dg.q_limits, dg.q_mvar)):
        unit = "mw" if dim == "p" else "mvar"
        lo_name, hi_name = f"{path}.{dim}_min_{unit}", f"{path}.{dim}_max_{unit}"
        _check(not math.isinf(lo) or lo < 0, lo_name, "a lower limit must be finite (or null)")
        _check(not math.isinf(hi) or hi > 0, hi_name, "an upper limit must be finite (or null)")
        _check(lo < hi, lo_name, f"must be < {hi_name.rsplit('.', 1)[1]} = {hi}, got {lo}")
        _check(lo <= base <= hi, f"{path}.{'p_mw' if dim == 'p' else 'q_mvar'}",
               f"setpoint {base} lies outside its limits [{lo}, {hi}]")
    _check_positive(dg.droop_p_hz_per_mw, f"{path}.droop_p_hz_per_mw")
    _check_positive(dg.droop_q_pu_per_mvar, f"{path}.droop_q_pu_per_mvar")
    _check_nonnegative(dg.cost_c1_per_mwh, f"{path}.cost_c1_per_mwh")
    _check_nonnegative(dg.cost_c2_per_mw2h, f"{path}.cost_c2_per_mw2h")


def validate(cfg: ScenarioConfig) -> None:
    """Check every range and cross-field rule of a scenario; raise :class:`ConfigError`."""
    _check_positive(cfg.dt_s, "dt_s")
    _check(1 <= cfg.episode_steps <= MAX_EPISODE_STEPS, "episode_steps",
           f"allowed range is [1, {MAX_EPISODE_STEPS}], got {cfg.episode_steps}")
    _check_positive(cfg.min_base, "min_base")
    _check(len(cfg.dgs) >= 1, "dgs", "at least one DG is required")
    seen_bus: dict[int, str] = {}
    seen_name: set[str] = set()
    for i, dg in enumerate(cfg.dgs):
        path = f"dgs[{i}]"
        _validate_dg(dg, path, cfg.min_base)
        _check(dg.name not in seen_name, f"{path}.name", f"duplicate DG name {dg.name!r}")
        _check(dg.bus not in seen_bus, f"{path}.bus",
               f"bus {dg.bus} already holds {seen_bus.get(dg.bus)}; one DG per bus")
        seen_name.add(dg.name)
        seen_bus[dg.bus] = dg.name
        _check(dg.bus != 0 or cfg.islanded, f"{path}.bus",
               "bus 0 is the PCC in grid-connected mode; allowed range is [1, 32]")
    gfm = [dg.name for dg in cfg.dgs if dg.kind == "gfm"]
    _check(len(gfm) >= 1, "dgs", "at least one GFM unit is required (the voltage backbone)")
    for i, dg in enumerate(cfg.dgs):
        if dg.kind == "gfm":
            continue
        _check(all(math.isfinite(v) for v in dg.p_limits + dg.q_limits), f"dgs[{i}]",
               "a GFL unit needs finite p_min_mw, p_max_mw, q_min_mvar and q_max_mvar")
    if cfg.reference_gfm is not None:
        _check(cfg.reference_gfm in gfm, "reference_gfm",
               f"must name a GFM unit, one of {gfm}; got {cfg.reference_gfm!r}")
    net = cfg.network
    _check_positive(net.load_scale, "network.load_scale")
    _check(0.9 <= net.slack_vm_pu <= 1.1, "network.slack_vm_pu",
           f"allowed range is [0.9, 1.1], got {net.slack_vm_pu}")
    _validate_load(cfg.load)
    pf = cfg.powerflow
    _check(0 < pf.tol_pu <= 1e-4, "powerflow.tol_pu",
           f"allowed range is (0, 1e-4], got {pf.tol_pu}")
    _check(1 <= pf.max_iter <= 10_000, "powerflow.max_iter",
           f"allowed range is [1, 10000], got {pf.max_iter}")
    _validate_control(cfg)
    _validate_physics(cfg)
    _validate_cyber(cfg)
    build_graph(cfg)  # Assumption 2, one component, W-MSR's F (rhpc_env.cyber.graph)


def _validate_control(cfg: ScenarioConfig) -> None:
    ctl = cfg.control
    _check(0 < ctl.c <= 1, "control.c", f"allowed range is (0, 1], got {ctl.c}")
    _check(0 <= ctl.c * ctl.pinning_gain <= 1, "control.pinning_gain",
           f"c * pinning_gain must lie in [0, 1], got {ctl.c * ctl.pinning_gain}")
    _check(0 < ctl.boundary_tol < 0.1, "control.boundary_tol",
           f"allowed range is (0, 0.1), got {ctl.boundary_tol}")
    _check(ctl.wmsr_f >= 0, "control.wmsr_f", f"must be >= 0, got {ctl.wmsr_f}")
    _check_nonnegative(ctl.gfl_lag_s, "control.gfl_lag_s")
    _check(ctl.gfl_x in ("commanded", "measured"), "control.gfl_x",
           f"allowed values are 'commanded', 'measured', got {ctl.gfl_x!r}")
    gfm = [dg.name for dg in cfg.dgs if dg.kind == "gfm"]
    for i, name in enumerate(ctl.pinned or ()):
        _check(name in gfm, f"control.pinned[{i}]", f"must name a GFM unit, one of {gfm}")
    att = ctl.attention
    _check(1 <= att.window <= 1000, "control.attention.window",
           f"allowed range is [1, 1000], got {att.window}")
    _check(0 < att.gamma <= 1, "control.attention.gamma",
           f"allowed range is (0, 1], got {att.gamma}")
    for i, s in enumerate(att.sigma):
        _check_nonnegative(s, f"control.attention.sigma[{i}]")


def _validate_physics(cfg: ScenarioConfig) -> None:
    """The dynamics section's ranges are checked when it is built (:class:`DynamicsParams`);
    under ``physics: dynamic`` also its sub-step and the one GFL lag."""
    _check(cfg.physics in typing.get_args(Physics), "physics",
           f"got {cfg.physics!r}, allowed values are {list(typing.get_args(Physics))}")
    if cfg.physics != "dynamic":
        return
    cfg.dynamics.check_step(cfg.dt_s)
    _check(cfg.control.gfl_lag_s == 0, "control.gfl_lag_s",
           f"must be 0 under physics: dynamic, whose GFL lag is dynamics.tau_gfl_s "
           f"({cfg.dynamics.tau_gfl_s} s); got {cfg.control.gfl_lag_s}")


def _validate_cyber(cfg: ScenarioConfig) -> None:
    names = [dg.name for dg in cfg.dgs]
    comm = cfg.comm
    for i, edge in enumerate(comm.edges):
        for end in edge:
            _check(end in names, f"comm.edges[{i}]", f"{end!r} is not a DG; DGs are {names}")
        _check(edge[0] != edge[1], f"comm.edges[{i}]", "a link needs two different DGs")
    _check(0 <= comm.tau_max_s <= 100 * cfg.dt_s, "comm.tau_max_s",
           f"allowed range is [0, {100 * cfg.dt_s}] (100 steps), got {comm.tau_max_s}")
    _check(0 <= comm.loss_prob < 1, "comm.loss_prob",
           f"allowed range is [0, 1), got {comm.loss_prob}")
    _check(0 <= comm.pcc_loss_prob <= 1, "comm.pcc_loss_prob",
           f"allowed range is [0, 1], got {comm.pcc_loss_prob}")
    fdi = cfg.fdi
    _check(fdi.f >= 0, "fdi.f", f"must be >= 0, got {fdi.f}")
    _check(0 <= fdi.per_node <= fdi.f, "fdi.per_node",
           f"allowed range is [0, f = {fdi.f}], got {fdi.per_node}")
    _check_nonnegative(fdi.start_s, "fdi.start_s")
    if fdi.attack is not None and Path(fdi.attack).suffix not in (".yaml", ".yml"):
        packaged = packaged_names("attacks")
        _check(fdi.attack in packaged, "fdi.attack",
               f"unknown attack {fdi.attack!r}; packaged attacks are {packaged} (or give a path "
               "to a YAML file)")
    for i, (src, dst) in enumerate(fdi.links or ()):
        _check(src in names and dst in names, f"fdi.links[{i}]",
               f"({src!r}, {dst!r}) must name two DGs; DGs are {names}")
    senders: dict[str, set[str]] = {}
    for src, dst in fdi.links or ():
        senders.setdefault(dst, set()).add(src)
    for dst, srcs in senders.items():
        _check(len(srcs) <= fdi.f, "fdi.links",
               f"{dst} receives {len(srcs)} compromised links ({sorted(srcs)}), more than "
               f"f = {fdi.f}: the f-local model allows at most f per receiver")
    det = cfg.detectors
    for i, s in enumerate(det.residual_std):
        _check_positive(s, f"detectors.residual_std[{i}]")
    _check_positive(det.chi2_threshold, "detectors.chi2_threshold")
    _check_nonnegative(det.cusum_drift, "detectors.cusum_drift")
    _check_positive(det.cusum_threshold, "detectors.cusum_threshold")
    _check(0 <= det.attention_threshold < 1, "detectors.attention_threshold",
           f"allowed range is [0, 1), got {det.attention_threshold}")
    _check(det.attention_steps >= 1, "detectors.attention_steps",
           f"must be >= 1, got {det.attention_steps}")


def _validate_load(load: LoadConfig) -> None:
    times = [p[0] for p in load.ramp.points]
    _check(len(times) >= 1, "load.ramp.points", "at least one breakpoint is required")
    for i, p in enumerate(load.ramp.points):
        _check(all(math.isfinite(v) for v in p), f"load.ramp.points[{i}]", "values must be finite")
    _check(all(b > a for a, b in zip(times, times[1:], strict=False)), "load.ramp.points",
           "breakpoint times must be strictly increasing")
    _check(times[0] >= 0, "load.ramp.points[0]", f"time must be >= 0, got {times[0]}")
    ou = load.ou
    _check_positive(ou.theta_per_s, "load.ou.theta_per_s")
    _check_nonnegative(ou.sigma_p_mw, "load.ou.sigma_p_mw")
    _check_nonnegative(ou.sigma_q_mvar, "load.ou.sigma_q_mvar")
    _check_positive(ou.max_step_p_mw, "load.ou.max_step_p_mw")
    _check_positive(ou.max_step_q_mvar, "load.ou.max_step_q_mvar")
    if load.profile == "csv":
        _check(load.csv_path is not None, "load.csv_path", "required when load.profile is 'csv'")


# --------------------------------------------------------------------------------------------
# Loading.


def config_dir() -> Path:
    """The packaged ``configs/`` folder, a real directory.

    An install (wheel or editable) maps ``configs/`` to the regular package ``rhpc_env.configs``,
    whose folder this is; a bare source tree on ``sys.path`` has no such package, so there it is
    the ``configs/`` beside ``rhpc_env/``. Anything but a folder on disk (a zip import) raises
    :class:`ConfigError`.
    """
    try:
        folder = resources.files("rhpc_env.configs")
    except ModuleNotFoundError:
        folder = Path(__file__).resolve().parent.parent / "configs"
    if not isinstance(folder, Path) or not folder.is_dir():
        raise ConfigError(f"the packaged configs are not a folder on disk: {folder!r}; "
                          "reinstall rhpc-env or pass YAML paths")
    return folder


def scenario_from_dict(data: Any) -> ScenarioConfig:
    """Build and validate a scenario from plain data (as parsed from YAML)."""
    cfg = build_dataclass(ScenarioConfig, data, "")
    validate(cfg)
    return cfg


def packaged_names(subdir: str = "") -> list[str]:
    """The names (file stems) of the packaged YAML files in ``configs/<subdir>``, sorted."""
    return sorted(p.stem for p in (config_dir() / subdir).glob("*.yaml"))


def resolve_path(name_or_path: str | Path, subdir: str = "") -> Path:
    """A packaged config name (``"islanded"``) or a path to a YAML file."""
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml"):
        if not path.is_file():
            raise ConfigError(f"config file {str(path)!r} does not exist")
        return path
    packaged = config_dir() / subdir / f"{name_or_path}.yaml"
    if not packaged.is_file():
        raise ConfigError(f"unknown config {str(name_or_path)!r}; packaged names are "
                          f"{packaged_names(subdir)}")
    return packaged


def read_yaml(path: Path) -> Any:
    """Parse one YAML file; a syntax error becomes a :class:`ConfigError` naming the file."""
    try:
        return yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML: {err}") from err


def load_config(name_or_path: str | Path = "islanded") -> ScenarioConfig:
    """Load and validate a scenario: a packaged name (``islanded``, ``grid_connected``) or a path.

    A relative ``load.csv_path`` or ``fdi.attack`` YAML path is resolved against the YAML
    file's folder.
    """
    path = resolve_path(name_or_path)
    cfg = scenario_from_dict(read_yaml(path))
    csv = cfg.load.csv_path
    if csv is not None and not Path(csv).is_absolute():
        cfg = dataclasses.replace(
            cfg, load=dataclasses.replace(cfg.load, csv_path=str(path.parent / csv))
        )
    attack = cfg.fdi.attack
    if attack is not None and Path(attack).suffix in (".yaml", ".yml"):
        attack_path = Path(attack) if Path(attack).is_absolute() else path.parent / attack
        _check(attack_path.is_file(), "fdi.attack", f"file {str(attack_path)!r} does not exist")
        cfg = cfg.replace(fdi=dataclasses.replace(cfg.fdi, attack=str(attack_path)))
    return cfg
