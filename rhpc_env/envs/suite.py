"""A suite of scripted FDI attacks over one sim batch: each member runs the attack drawn for it.

:class:`AttackSuite` duck-types :class:`rhpc_env.cyber.attacks.ScriptedAttack` (``reset`` /
``inject``), so it can stand in ``SimParams.attack`` and the sim applies it like any scripted
attack: the injection is computed inside ``sim.step`` from the packets actually delivered (the
replay attack needs them), on the member's own clock, only on compromised links of attacked
members. Each member's attack is the index ``kind[b]`` into the suite's names; the name
``"none"`` is the attack-free choice.

The state :class:`SuiteState` keeps the per-member draws of every attack of the suite with the
batch axis first (``sign``, ``phase`` (B, K, N, N, 2); ``buffer`` (B, R, L, N, N, 2) for the R
replay attacks), so ``sim.reset_members`` splices restarted rows as it does for one attack. The
``kind`` field is not spliced by the sim: the owner (the RL core) draws the kinds from each
member's generator and sets them with :meth:`AttackSuite.with_kinds` after every reset.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from rhpc_env.config import ScenarioConfig
from rhpc_env.cyber.attacks import AttackState, ScriptedAttack, list_attacks, load_attack

NONE = "none"


def resolve_attack_names(attacks: str | Sequence[str] | None, cfg: ScenarioConfig) -> tuple:
    """The attack names a non-learning attacker plays, one drawn per episode.

    ``None``: the scenario's ``fdi.attack`` (or ``"none"`` when it has none); ``"suite"``: every
    packaged attack (:func:`rhpc_env.cyber.attacks.list_attacks`); a name or a sequence of names
    (packaged names, YAML paths, or ``"none"``).
    """
    if attacks is None:
        return (cfg.fdi.attack if cfg.fdi.attack is not None else NONE,)
    if isinstance(attacks, str):
        return tuple(list_attacks()) if attacks == "suite" else (attacks,)
    names = tuple(attacks)
    if not names:
        raise ValueError("attacks: give at least one attack name (or 'none')")
    return names


@dataclass
class SuiteState:
    """Per-member state of an :class:`AttackSuite` (leading batch axis everywhere but batch/n)."""

    batch: int
    n: int
    sign: np.ndarray  # (B, K, N, N, 2)
    phase: np.ndarray  # (B, K, N, N, 2)
    buffer: np.ndarray | None  # (B, R, L, N, N, 2) replay recordings, None without replay
    kind: np.ndarray  # (B,) int: index of each member's attack in the suite


class AttackSuite:
    """K scripted attacks; member b runs attack ``kind[b]`` (see the module docstring)."""

    def __init__(self, names: Sequence[str], cfg: ScenarioConfig) -> None:
        self.names = tuple(str(n) for n in names)
        self.attacks: list[ScriptedAttack | None] = [
            None if name == NONE else ScriptedAttack(
                load_attack(name), cfg.fdi.start_s, cfg.dt_s, cfg.detectors)
            for name in self.names
        ]
        self.replay_slot = {}
        for a, attack in enumerate(self.attacks):
            if attack is not None and attack.cfg.kind == "replay":
                self.replay_slot[a] = len(self.replay_slot)
        self.record_steps = max(
            [self.attacks[a].record_steps for a in self.replay_slot], default=0)
        self.is_attack = np.array([a is not None for a in self.attacks])  # (K,): not "none"
        self.names_array = np.asarray(self.names)

    @property
    def k(self) -> int:
        return len(self.names)

    def reset(
        self, batch: int, n: int, rngs: Sequence[np.random.Generator] | None = None
    ) -> SuiteState:
        """Fresh state for ``batch`` members; every attack draws what it needs, in suite order."""
        k = self.k
        sign = np.ones((batch, k, n, n, 2))
        phase = np.zeros((batch, k, n, n, 2))
        for a, attack in enumerate(self.attacks):
            if attack is not None and attack.cfg.needs_rng:
                sub = attack.reset(batch, n, rngs)
                sign[:, a] = sub.sign
                phase[:, a] = sub.phase
        buffer = None
        if self.replay_slot:
            buffer = np.zeros((batch, len(self.replay_slot), self.record_steps, n, n, 2))
        return SuiteState(batch=batch, n=n, sign=sign, phase=phase, buffer=buffer,
                          kind=np.zeros(batch, dtype=np.int64))

    @staticmethod
    def with_kinds(
        state: SuiteState, kind: np.ndarray, mask: np.ndarray | None = None
    ) -> SuiteState:
        """``state`` with ``kind`` set (on the rows where ``mask``, default all)."""
        kind = np.asarray(kind, dtype=np.int64)
        new = kind if mask is None else np.where(mask, kind, state.kind)
        return replace(state, kind=new)

    def inject(
        self,
        state: SuiteState,
        k: int | np.ndarray,
        t: float | np.ndarray,
        x_true_sent: np.ndarray,
        compromised: np.ndarray,
    ) -> tuple[SuiteState, np.ndarray]:
        """phi (B, N, N, 2): each member's own attack on its compromised links."""
        phi = np.zeros(np.shape(x_true_sent))
        for a, attack in enumerate(self.attacks):
            if attack is None or not np.any(attack.active(t)):
                continue
            member = state.kind == a
            if not member.any():
                continue
            buf = None
            if a in self.replay_slot:
                buf = state.buffer[:, self.replay_slot[a], : attack.record_steps]
            sub = AttackState(batch=state.batch, n=state.n, sign=state.sign[:, a],
                              phase=state.phase[:, a], buffer=buf)
            _, part = attack.inject(sub, k, t, x_true_sent, compromised & member[:, None, None])
            phi += part
        return state, phi


__all__ = ["NONE", "AttackSuite", "SuiteState", "resolve_attack_names"]
