"""Policies that act through the environments' action spaces.

* :mod:`agents.scripted`: the scripted FDI attacks of ``configs/attacks`` as attacker policies;
* :mod:`agents.reference`: the paper's RHPC defender (the scenario's fixed sigma) and the
  no-attack attacker;
* :mod:`agents.loader`: a trained Stable-Baselines3 model (``.zip``) as a policy.

Every policy is a callable ``policy(obs) -> action`` on one observation or a batch, with a
``reset()`` to call at each episode start.
"""

from agents.loader import SB3Policy, detect_algo, load_sb3_policy
from agents.reference import NoAttack, ReferenceDefender
from agents.scripted import ScriptedAttackPolicy, scripted_policies

__all__ = [
    "NoAttack",
    "ReferenceDefender",
    "SB3Policy",
    "ScriptedAttackPolicy",
    "detect_algo",
    "load_sb3_policy",
    "scripted_policies",
]
