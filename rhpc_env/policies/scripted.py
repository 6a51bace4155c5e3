"""The scripted FDI attacks of ``configs/attacks`` as policies over the attacker's action space.

``ScriptedAttackPolicy(env, "ramp")(obs)`` returns the action that makes the learned-attacker
channel inject what :class:`rhpc_env.cyber.attacks.ScriptedAttack` would (same formulas, same
start ``fdi.start_s``, on every valid slot), read from the observation alone: the step k from the
``time`` feature (k = round(time * T)), the switch from ``active``, the current injection from
``phi`` (rate form) and the true packet values from ``sent`` (replay). So a scripted attack can
be evaluated, or used as a baseline or an opponent, exactly where a learned attacker would be.

Limits of the action space (documented, not hidden):

* the action is clipped to [-1, 1], so an injection beyond ``phi_max`` (the exponential attack
  with phi_max = 1, a long ramp) saturates at phi_max: build the env with a larger ``phi_max``
  or ``injection_form="rate"`` to express it (in rate form an increment beyond phi_max per step
  is spread over several steps);
* in ``injection_form="hold"`` the action moves the value the receiver holds, so the policy
  steers it towards the last observed true value plus the wanted injection, at most phi_max a
  step: it lags the sim's attack by a packet, and more where the true value moves faster;
* ``replay`` records and replays the last *observed* true value of each slot (the packet that
  will be delivered in the coming step is not observable before it is sent), so it lags the
  sim's replay by one delivered packet;
* random signs / phases (``random_sign`` / ``random_phase``) are drawn per slot from the
  policy's own generator (``seed``), not from the env's.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from rhpc_env.cyber.attacks import (
    EXP_CAP,
    KIND_PARAMS,
    AttackConfig,
    covert_rate,
    list_attacks,
    load_attack,
)
from rhpc_env.policies._util import core_of

_T_EPS = 1e-9


class ScriptedAttackPolicy:
    """``policy(obs) -> action`` for one observation (D,) or a batch (B, D); ``reset()`` clears
    the replay recording (call it at every episode start)."""

    def __init__(self, env: Any, attack: str | AttackConfig, seed: int | None = None) -> None:
        core = core_of(env)
        self.cfg = load_attack(attack) if isinstance(attack, str) else attack
        self.name = attack if isinstance(attack, str) else self.cfg.kind
        opt = core.options
        self.phi_max = float(opt.phi_max)
        self.form = opt.injection_form
        self.dt, self.T, self.start_s, self.S = core.dt, core.T, core.start_s, core.S
        self.idx = core.obs_indices("attacker")
        self.k_start = math.ceil((self.start_s - _T_EPS) / self.dt - 1e-9)
        self.dims = np.asarray(self.cfg.dims, dtype=float) > 0
        rng = np.random.default_rng(seed)
        params = KIND_PARAMS[self.cfg.kind]
        self.sign = np.ones((self.S, 2))
        if self.cfg.random_sign and "random_sign" in params:
            self.sign = 2.0 * rng.integers(0, 2, size=(self.S, 2)) - 1.0
        self.phase = np.zeros((self.S, 2))
        if self.cfg.random_phase and "random_phase" in params:
            self.phase = rng.uniform(0.0, 2.0 * math.pi, size=(self.S, 2))
        self.rate = covert_rate(self.cfg, core.cfg.detectors) if self.cfg.kind == "covert" \
            else np.zeros(2)
        self.record_steps = max(1, round(self.cfg.record_s / self.dt))
        self._buffer: np.ndarray | None = None

    def reset(self) -> None:
        self._buffer = None

    def injection(self, obs: np.ndarray) -> np.ndarray:
        """(B, S, 2) the injection the scripted attack wants at the coming step (x units)."""
        o = np.atleast_2d(np.asarray(obs, dtype=np.float64))
        b = o.shape[0]
        k = np.rint(o[:, self.idx["time"]] * self.T).astype(np.int64)
        t = k * self.dt
        on = o[:, self.idx["active"]] > 0.5
        te = np.maximum(0.0, t - self.start_s)[:, None, None]
        n_since = np.maximum(k - self.k_start, 0)
        cfg = self.cfg
        kind = cfg.kind
        if kind == "bias":
            val = cfg.a * self.sign * np.ones((b, 1, 1))
        elif kind == "ramp":
            val = cfg.a * te * self.sign
        elif kind == "sinusoid":
            val = cfg.a * np.sin(2.0 * math.pi * cfg.freq_hz * te + self.phase)
        elif kind == "exponential":
            expo = np.minimum(cfg.b_per_s * te, math.log(EXP_CAP / abs(cfg.a)))
            val = cfg.a * np.exp(expo) * self.sign
        elif kind == "covert":
            val = self.rate * (n_since + 1)[:, None, None] * self.sign
        else:  # replay
            sent = o[:, self.idx["sent"]]
            if self._buffer is None or self._buffer.shape[0] != b:
                self._buffer = np.zeros((b, self.record_steps, self.S, 2))
            recording = on & (n_since < self.record_steps)
            slot = np.where(recording, n_since, (n_since - self.record_steps) % self.record_steps)
            rows = np.arange(b)
            self._buffer[rows[recording], slot[recording]] = sent[recording]
            val = np.where(recording[:, None, None], 0.0, self._buffer[rows, slot] - sent)
        if cfg.max_abs is not None and "max_abs" in KIND_PARAMS[kind]:
            val = np.clip(val, -cfg.max_abs, cfg.max_abs)
        valid = o[:, self.idx["valid"]] > 0.5
        mask = on[:, None, None] & valid[:, :, None] & self.dims
        return np.where(mask, val, 0.0)

    def __call__(self, obs: Any) -> np.ndarray:
        o = np.asarray(obs, dtype=np.float64)
        phi = self.injection(o)
        b = phi.shape[0]
        rows = np.atleast_2d(o)
        if self.form == "rate":
            a = (phi - rows[:, self.idx["phi"]] * self.phi_max) / self.phi_max
        elif self.form == "hold":
            a = (rows[:, self.idx["sent"]] + phi - rows[:, self.idx["received"]]) / self.phi_max
        else:
            a = phi / self.phi_max
        a = np.clip(a, -1.0, 1.0).reshape(b, -1).astype(np.float32)
        return a[0] if o.ndim == 1 else a


def scripted_policies(env: Any, seed: int | None = None) -> dict[str, ScriptedAttackPolicy]:
    """Every packaged attack (``list_attacks()``) as a policy for ``env``'s attacker."""
    return {name: ScriptedAttackPolicy(env, name, seed) for name in list_attacks()}


__all__ = ["ScriptedAttackPolicy", "scripted_policies"]
