"""The scripted FDI attacks of ``configs/attacks`` as policies over the attacker's action space.

``ScriptedAttackPolicy(env, "ramp")(obs)`` returns the action that makes the learned-attacker
channel inject what :class:`rhpc_env.cyber.attacks.ScriptedAttack` would (its own waveform
kernel, :meth:`~rhpc_env.cyber.attacks.ScriptedAttack.injection`, run on the observed slots; the
same start ``fdi.start_s`` and first attacked step), read from the observation alone: the step
k from the ``time`` feature (k = round(time * T)), the switch from ``active``, the current
injection from ``phi`` (rate form) and the true packet values from ``sent`` (replay). So a
scripted attack can be evaluated, or used as a baseline or an opponent, exactly where a learned
attacker would be.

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

from typing import Any

import numpy as np

from rhpc_env.cyber.attacks import (
    AttackConfig,
    ScriptedAttack,
    link_draws,
    list_attacks,
    load_attack,
)
from rhpc_env.policies._util import core_of


class ScriptedAttackPolicy:
    """``policy(obs) -> action`` for one observation (D,) or a batch (B, D); ``reset()`` clears
    the replay recording (call it at every episode start).

    The injection comes from :meth:`rhpc_env.cyber.attacks.ScriptedAttack.injection`, the sim's
    own waveform kernel, on the observed slots (B, 1, S), attacking where ``active`` and on the
    ``valid`` slots; ``sign`` and ``phase`` (S, 2) are the policy's draws
    (:func:`rhpc_env.cyber.attacks.link_draws` from ``seed``).
    """

    def __init__(self, env: Any, attack: str | AttackConfig, seed: int | None = None) -> None:
        core = core_of(env)
        self.cfg = load_attack(attack) if isinstance(attack, str) else attack
        self.name = attack if isinstance(attack, str) else self.cfg.kind
        opt = core.options
        self.phi_max = float(opt.phi_max)
        self.form = opt.injection_form
        self.dt, self.T, self.S = core.dt, core.T, core.S
        self.idx = core.obs_indices("attacker")
        self.attack = ScriptedAttack(self.cfg, core.start_s, self.dt, core.cfg.detectors)
        self.record_steps = self.attack.record_steps
        self.sign, self.phase = link_draws(self.cfg, np.random.default_rng(seed), (self.S, 2))
        self._buffer: np.ndarray | None = None

    def reset(self) -> None:
        self._buffer = None

    def injection(self, obs: np.ndarray) -> np.ndarray:
        """(B, S, 2) the injection the scripted attack wants at the coming step (x units)."""
        o = np.atleast_2d(np.asarray(obs, dtype=np.float64))
        b = o.shape[0]
        k = np.rint(o[:, self.idx["time"]] * self.T).astype(np.int64)
        on = o[:, self.idx["active"]] > 0.5
        valid = o[:, self.idx["valid"]] > 0.5
        sent = np.ascontiguousarray(o[:, self.idx["sent"]])[:, None]
        if self.cfg.kind == "replay" and (self._buffer is None or self._buffer.shape[0] != b):
            self._buffer = np.zeros((b, self.record_steps, 1, self.S, 2))
        per_member = (b, 1, self.S, 2)
        phi = self.attack.injection(
            k, k * self.dt, on, np.ascontiguousarray(np.broadcast_to(self.sign, per_member)),
            np.ascontiguousarray(np.broadcast_to(self.phase, per_member)),
            self._buffer if self.cfg.kind == "replay" else None, sent,
            np.ascontiguousarray(valid[:, None]))
        return phi[:, 0]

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
