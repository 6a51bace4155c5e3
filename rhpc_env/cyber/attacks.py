"""Scripted false-data-injection (FDI) attacks: the injection phi of eq. (fdi_model).

On a compromised link j -> i the receiver gets x~_ij(k) = x_j(k - tau_ij) + beta_ij(k) phi_ij(k),
with beta_ij = 1 from ``fdi.start_s`` on. This module produces phi (B, N, N, 2), indexed
[b, receiver i, sender j, dim] (dim 0 = P, dim 1 = Q), for a batch of B microgrids in lockstep;
the channel adds it to the delivered packets. phi is exactly 0 on links that are not compromised,
in dimensions the attack leaves alone (``dims``) and before ``start_s``.

Values are standardized increments: dimensionless, a fraction of the sending DG's base power.
With t0 = ``start_s``, te = t - t0 and n = the number of steps since the first attacked step
(0 at that step), the kinds are (s = +-1 a per-link sign, 1 unless ``random_sign``):

* ``bias``: phi = s a.
* ``ramp``: phi = s a te (a per second), optionally clipped at +-``max_abs``.
* ``sinusoid``: phi = a sin(2 pi f te + theta) (theta per link when ``random_phase``, else 0).
* ``exponential``: phi = s a e^(b te), the paper's unbounded FDI, capped at ``EXP_CAP`` = 1e12
  (and at ``max_abs`` if set) so that it stays finite.
* ``replay``: during the first ``record_s`` seconds from t0 the attacker records the true packet
  values and passes them unchanged (phi = 0); then it replays the recording in a loop,
  phi = recorded - true, so the receiver sees stale data.
* ``covert``: a slow drift in the detectors' blind spot, phi(k) = phi(k-1) + s rate, i.e.
  phi = s rate (n + 1), optionally capped at +-``max_abs``. The detectors test the residual
  between the received value and a one-step predictor estimate, normalised by ``residual_std``;
  an injection adds at most its per-step increment to that residual, so the increment is sized
  to a fraction ``margin`` < 1 of what the detectors tolerate per step: its normalised norm
  ||rate / residual_std||_2 equals margin * min(cusum_drift, sqrt(chi2_threshold)). Without
  noise neither the CUSUM statistic (which only grows when ||r / std|| > cusum_drift) nor the
  chi-square test ever moves; with noise it adds at most that much per step. Stealth is measured
  against :mod:`rhpc_env.cyber.detectors`, not assumed. See :func:`covert_rate`.

Randomness (per-link signs, phases) is drawn at :meth:`ScriptedAttack.reset` from one
``np.random.Generator`` per batch member, in member order, so that a member's attack does not
depend on the others (:func:`link_draws`). A generator is only drawn from when the config asks
for randomness (``random_sign`` / ``random_phase``): pass a dedicated child generator if other
components must not see their draws shift with the attack config.

The waveforms are written once, in one compiled kernel (numba) over the members and any layout
of links (:meth:`ScriptedAttack.injection`): the sim's links (B, N, N) through
:meth:`ScriptedAttack.inject`, and the attacker's observed slots (B, 1, S) of
:class:`rhpc_env.policies.ScriptedAttackPolicy`, which plays these attacks through the action
space.

:class:`AttackConfig` declares each parameter's range beside it (:mod:`rhpc_env.config.fields`);
:func:`validate_attack` checks them and the rules across them, in the one error format.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numba
import numpy as np

from rhpc_env.config.fields import Bool, Choice, Each, Float, OneOf, check, ranged
from rhpc_env.config.files import config_dir, packaged_names, read_yaml, resolve_path
from rhpc_env.config.loading import build_dataclass
from rhpc_env.config.schema import DetectorConfig, ScenarioConfig
from rhpc_env.errors import ConfigError, refuse

EXP_CAP = 1e12  # magnitude cap of the exponential attack, so that phi stays finite
MAX_RECORD_S = 60.0
"""Longest replay recording: the buffer holds every link's packets for record_s / dt steps
(0.4 kB a step per microgrid: 2.4 MB at 60 s and 10 ms)."""
_T_EPS = 1e-9  # tolerance on t >= start_s (t = k * dt is a float product)

AttackKind = Literal["bias", "ramp", "sinusoid", "exponential", "replay", "covert"]


def first_attack_step(start_s: float, dt_s: float) -> int:
    """The first step k whose injection acts: the first k >= 0 with k * dt_s >= start_s, up to
    float rounding (the one formula of the env, the scripted attacks, the studies and the
    training scripts)."""
    return max(0, math.ceil((start_s - _T_EPS) / dt_s - 1e-9))


# Parameters each kind reads (besides ``kind`` and ``dims``); a YAML file that sets another one is
# rejected, so that a typo like ``freq_hz`` in a ramp file does not pass silently.
KIND_PARAMS: dict[str, frozenset[str]] = {
    "bias": frozenset({"a", "random_sign"}),
    "ramp": frozenset({"a", "random_sign", "max_abs"}),
    "sinusoid": frozenset({"a", "freq_hz", "random_phase"}),
    "exponential": frozenset({"a", "b_per_s", "random_sign", "max_abs"}),
    "replay": frozenset({"record_s"}),
    "covert": frozenset({"margin", "random_sign", "max_abs"}),
}


@dataclass(frozen=True)
class AttackConfig:
    """One scripted attack. Units: x (dimensionless, a fraction of the DG's base power), s, Hz.

    ``dims``: (P, Q) flags, 1.0 = attacked, 0.0 = left alone; at least one must be 1.
    ``a``: bias value [x] (bias), slope [x/s] (ramp), amplitude [x] (sinusoid), initial value
    [x] at t0 (exponential). ``b_per_s``: exponential growth rate [1/s]. ``freq_hz``: sinusoid
    frequency [Hz]. ``record_s``: replay recording window [s]. ``margin``: covert increment as a
    fraction (0, 1) of the detectors' per-step tolerance. ``max_abs``: optional magnitude cap [x]
    (ramp, exponential, covert; null = none). ``random_sign``: a +-1 sign per link and dimension
    drawn at reset. ``random_phase``: a sinusoid phase per link and dimension uniform in [0, 2 pi).
    """

    kind: AttackKind = ranged(rule=OneOf(AttackKind))
    dims: tuple[float, float] = ranged((1.0, 1.0), Each(Choice(0.0, 1.0)))
    a: float = ranged(0.05, Float())
    b_per_s: float = ranged(2.0, Float(0))
    freq_hz: float = ranged(0.5, Float(0, low_open=True))
    record_s: float = ranged(1.0, Float(0, MAX_RECORD_S, low_open=True))
    margin: float = ranged(0.5, Float(0, 1, low_open=True, high_open=True))
    max_abs: float | None = ranged(None, Float(0, low_open=True, optional=True))
    random_sign: bool = ranged(False, Bool())
    random_phase: bool = ranged(False, Bool())

    def uses(self, param: str) -> bool:
        """Whether this kind reads ``param`` (:data:`KIND_PARAMS`)."""
        return param in KIND_PARAMS[self.kind]

    @property
    def needs_rng(self) -> bool:
        """Whether :meth:`ScriptedAttack.reset` draws from the per-member generators."""
        return (self.random_sign and self.uses("random_sign")) or (
            self.random_phase and self.uses("random_phase"))


def validate_attack(cfg: AttackConfig, label: Callable[[str], str] = lambda name: name) -> None:
    """Check the ranges of an :class:`AttackConfig` and the rules across its fields (a dimension
    attacked, an exponential's nonzero start); raise :class:`ConfigError` naming the field
    (``label`` turns its name into the one shown)."""
    check(cfg, label=label)
    if 1.0 not in cfg.dims:
        raise refuse(label("dims"), "(P, Q) flags with at least one 1.0 (a dimension attacked)",
                     cfg.dims)
    if cfg.kind == "exponential" and cfg.a == 0.0:
        raise refuse(label("a"), "a number != 0 for the exponential attack (its initial value)",
                     cfg.a)


def attack_from_dict(data: Any, source: str = "attack") -> AttackConfig:
    """Build and validate an :class:`AttackConfig` from plain data (as parsed from YAML).

    Errors read ``<source>: <field> must be ...``; a parameter that the kind does not read is
    refused, so that a typo like ``freq_hz`` in a ramp file does not pass silently.
    """
    def label(name: str) -> str:
        return f"{source}: {name}"

    if not isinstance(data, dict):
        raise refuse(source, "a mapping", data, wrong_type=True)
    cfg = build_dataclass(AttackConfig, data, "", label)
    allowed = KIND_PARAMS[cfg.kind] | {"kind", "dims"}
    extra = sorted(set(data) - allowed)
    if extra:
        raise refuse(label(extra[0]), f"a parameter of kind {cfg.kind!r}, one of "
                     f"{sorted(allowed)}", data[extra[0]])
    validate_attack(cfg, label)
    return cfg


def load_attack(name_or_path: str | Path) -> AttackConfig:
    """Load a packaged attack (``"ramp"``, see :func:`list_attacks`) or a YAML file path."""
    path = resolve_path(name_or_path, subdir="attacks")
    return attack_from_dict(read_yaml(path), source=str(path))


def list_attacks() -> list[str]:
    """Names of the packaged attacks in ``configs/attacks/``, sorted; none is a broken install."""
    names = packaged_names("attacks")
    if not names:
        raise ConfigError(f"no packaged attacks in {config_dir() / 'attacks'}; reinstall rhpc-env")
    return names


def covert_rate(cfg: AttackConfig, detector: DetectorConfig) -> np.ndarray:
    """(2,) per-step increment [x] of the covert attack in (P, Q), before the per-link sign.

    rate_m = z * residual_std_m * dims_m / sqrt(sum(dims)) with z = margin *
    min(cusum_drift, sqrt(chi2_threshold)), so that ||rate / residual_std||_2 = z: below the CUSUM
    drift (the statistic never grows on it) and below the chi-square threshold. cusum_drift = 0
    leaves no blind spot: the rate is 0.
    """
    dims = np.asarray(cfg.dims, dtype=float)
    std = np.asarray(detector.residual_std, dtype=float)
    z = cfg.margin * min(detector.cusum_drift, math.sqrt(detector.chi2_threshold))
    return z * std * dims / math.sqrt(float(dims.sum()))


@dataclass
class AttackState:
    """Per-episode state of a :class:`ScriptedAttack` (updated in place by ``inject``).

    ``sign``/``phase``: (B, N, N, 2) per-link draws (1 / 0 when not random). ``buffer``:
    (B, L, N, N, 2) replay recording (None for other kinds), ``L`` = record steps.
    """

    batch: int
    n: int
    sign: np.ndarray
    phase: np.ndarray
    buffer: np.ndarray | None = None


def link_draws(cfg: AttackConfig, rng: np.random.Generator,
               shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(sign, phase) of ``shape`` (links x 2 dims): signs (integers in {0, 1} -> -1/+1) when
    ``random_sign``, then phases (uniform [0, 2 pi)) when ``random_phase``, each drawn from
    ``rng`` only where the kind reads it; else ones and zeros."""
    sign, phase = np.ones(shape), np.zeros(shape)
    if cfg.random_sign and cfg.uses("random_sign"):
        sign = 2.0 * rng.integers(0, 2, size=shape) - 1.0
    if cfg.random_phase and cfg.uses("random_phase"):
        phase = rng.uniform(0.0, 2.0 * math.pi, size=shape)
    return sign, phase


class ScriptedAttack:
    """A scripted FDI attack over a batch: ``reset`` once per episode, ``inject`` once per step.

    ``start_s``: when beta turns to 1 (the scenario's ``fdi.start_s``); ``dt_s``: the step (used
    for the replay window); ``detector``: the detectors the covert attack hides from (required for
    kind ``covert``). ``inject`` is called at every step; each member's clock is its own k and t,
    its attack counting from the first step with t >= start_s (the replay records from there).
    """

    def __init__(
        self,
        cfg: AttackConfig,
        start_s: float,
        dt_s: float,
        detector: DetectorConfig | None = None,
    ) -> None:
        validate_attack(cfg)
        start_s = Float(0).check("start_s", start_s)
        dt_s = Float(0, low_open=True).check("dt_s", dt_s)
        if cfg.kind == "covert" and detector is None:
            raise refuse("detector", "the DetectorConfig the covert attack hides from", None)
        self.cfg = cfg
        self.start_s = start_s
        self.dt_s = dt_s
        self.detector = detector
        self.dims_mask = np.asarray(cfg.dims, dtype=float) > 0  # (2,)
        self.record_steps = max(1, round(cfg.record_s / dt_s))
        self.rate = covert_rate(cfg, detector) if cfg.kind == "covert" else np.zeros(2)
        self.k_start = first_attack_step(self.start_s, self.dt_s)
        self._kind = KINDS.index(cfg.kind)  # its code in the compiled kernel
        self._omega = 2.0 * math.pi * cfg.freq_hz
        # exponential: |a| e^(b te) <= EXP_CAP <=> b te <= ln(EXP_CAP / |a|): the exponent is
        # clipped there first, so that exp never overflows
        self._log_cap = math.log(EXP_CAP / abs(cfg.a)) if cfg.kind == "exponential" else 0.0
        has_cap = cfg.max_abs is not None and cfg.uses("max_abs")
        self._cap = float(cfg.max_abs) if has_cap else math.inf  # |phi| <= cap (NaN stays)

    def reset(
        self, batch: int, n: int, rngs: Sequence[np.random.Generator] | None = None
    ) -> AttackState:
        """Fresh state for B = ``batch`` microgrids of ``n`` DGs; ``rngs``: one generator each.

        Draws, per member in order, only what the config needs (:func:`link_draws` of shape
        (N, N, 2)).
        """
        shape = (batch, n, n, 2)
        sign = np.ones(shape)
        phase = np.zeros(shape)
        if self.cfg.needs_rng:
            if rngs is None or len(rngs) != batch:
                got = "None" if rngs is None else f"{len(rngs)}"
                raise ValueError(f"need one generator per batch member ({batch}), got {got}")
            for b, rng in enumerate(rngs):
                sign[b], phase[b] = link_draws(self.cfg, rng, shape[1:])
        buffer = None
        if self.cfg.kind == "replay":
            buffer = np.zeros((batch, self.record_steps, n, n, 2))
        return AttackState(batch=batch, n=n, sign=sign, phase=phase, buffer=buffer)

    def active(self, t: float | np.ndarray) -> bool | np.ndarray:
        """Whether beta = 1 at time t (t >= start_s, up to float rounding); elementwise."""
        return np.asarray(t) + _T_EPS >= self.start_s

    def inject(
        self,
        state: AttackState,
        k: int | np.ndarray,
        t: float | np.ndarray,
        x_true_sent: np.ndarray,
        compromised: np.ndarray,
    ) -> tuple[AttackState, np.ndarray]:
        """The injection phi (B, N, N, 2) at step k, time t (scalars, or (B,) per member).

        ``x_true_sent`` (B, N, N, 2): the true values x_j(k - tau_ij) in the packets delivered to
        i (only ``replay`` reads them; non-finite values are the caller's). ``compromised``
        (B, N, N) bool: the attacked links. Members may be at different steps (a vector env
        resets them one by one): each member's attack runs on its own clock, its first attacked
        step being the first k with t >= start_s. Returns the (in-place updated) state and phi.
        """
        shape = (state.batch, state.n, state.n, 2)
        x = np.asarray(x_true_sent, dtype=float)
        comp = np.asarray(compromised, dtype=bool)
        if x.shape != shape or comp.shape != shape[:3]:
            raise ValueError(
                f"expected x_true_sent {shape} and compromised {shape[:3]}, "
                f"got {x.shape} and {comp.shape}"
            )
        k = np.asarray(k, dtype=np.int64)
        t = np.asarray(t, dtype=float)
        if k.shape != (state.batch,):
            k = np.ascontiguousarray(np.broadcast_to(k, (state.batch,)))
        if t.shape != (state.batch,):
            t = np.ascontiguousarray(np.broadcast_to(t, (state.batch,)))
        phi = self.injection(k, t, None, state.sign, state.phase, state.buffer,
                             np.ascontiguousarray(x), np.ascontiguousarray(comp))
        return state, phi

    def injection(self, k: np.ndarray, t: np.ndarray, active: np.ndarray | None,
                  sign: np.ndarray, phase: np.ndarray, buffer: np.ndarray | None, x: np.ndarray,
                  links: np.ndarray) -> np.ndarray:
        """phi (B, P, Q, 2) on links of any layout (B, P, Q) (the sim's (B, N, N), a policy's
        slots (B, 1, S)): member b at step ``k[b]``, time ``t[b]``, attacking where
        ``active[b]`` (B,) bool (None: where :meth:`active` at ``t[b]``), on the ``links``
        (B, P, Q) bool, with per-link ``sign`` and ``phase`` (B, P, Q, 2); ``replay`` records
        the true values ``x`` (B, P, Q, 2) in ``buffer`` (B, record_steps, P, Q, 2) and replays
        them."""
        cfg = self.cfg
        return _inject_kernel(
            self._kind, cfg.a, cfg.b_per_s, self._omega, self._log_cap, self._cap, self.rate,
            self.record_steps, self.start_s, self.k_start, sign, phase,
            buffer if buffer is not None else _NO_BUFFER, x, links, self.dims_mask, active, k, t)


KINDS: tuple[str, ...] = ("bias", "ramp", "sinusoid", "exponential", "covert", "replay")
BIAS, RAMP, SINUSOID, EXPONENTIAL, COVERT, REPLAY = range(6)  # codes in the compiled kernel
_NO_BUFFER = np.zeros((1, 1, 1, 1, 1))


@numba.njit(cache=True)
def _inject_kernel(kind, a, b_per_s, omega, log_cap, cap, rate, record_steps, start_s, k_start,
                   sign, phase, buffer, x, comp, dims, active, k, t):  # pragma: no cover
    """phi (B, P, Q, 2) of :meth:`ScriptedAttack.injection` (writes the replay recording)."""
    b, n_p, n_q = comp.shape
    phi = np.zeros((b, n_p, n_q, 2))
    for bb in range(b):
        if active is None:  # pruned at compile time: the sim's clock, the time rule
            if not t[bb] + _T_EPS >= start_s:
                continue  # beta = 0 before start_s
        elif not active[bb]:
            continue
        n_since = max(k[bb] - k_start, 0)
        te = max(0.0, t[bb] - start_s)
        magnitude = a * math.exp(min(b_per_s * te, log_cap)) if kind == EXPONENTIAL else 0.0
        recording = n_since < record_steps
        slot = n_since if recording else (n_since - record_steps) % record_steps
        for i in range(n_p):
            for j in range(n_q):
                for m in range(2):
                    s = sign[bb, i, j, m]
                    if kind == BIAS:
                        val = a * s
                    elif kind == RAMP:
                        val = (a * te) * s
                    elif kind == SINUSOID:
                        val = a * math.sin(omega * te + phase[bb, i, j, m])
                    elif kind == EXPONENTIAL:
                        val = magnitude * s
                    elif kind == COVERT:
                        val = rate[m] * (n_since + 1) * s
                    elif recording:  # replay: record the true values, pass them unchanged
                        buffer[bb, slot, i, j, m] = x[bb, i, j, m]
                        val = 0.0
                    else:  # then loop the recording
                        val = buffer[bb, slot, i, j, m] - x[bb, i, j, m]
                    if val < -cap:
                        val = -cap
                    if val > cap:
                        val = cap
                    if comp[bb, i, j] and dims[m]:
                        phi[bb, i, j, m] = val
    return phi


def attack_from_scenario(cfg: ScenarioConfig) -> ScriptedAttack | None:
    """The scenario's scripted attack (``fdi.attack`` from ``fdi.start_s``), or None if none."""
    if cfg.fdi.attack is None:
        return None
    return ScriptedAttack(load_attack(cfg.fdi.attack), cfg.fdi.start_s, cfg.dt_s, cfg.detectors)


__all__ = [
    "EXP_CAP",
    "KIND_PARAMS",
    "AttackConfig",
    "AttackState",
    "ScriptedAttack",
    "attack_from_dict",
    "attack_from_scenario",
    "covert_rate",
    "first_attack_step",
    "link_draws",
    "list_attacks",
    "load_attack",
    "validate_attack",
]
