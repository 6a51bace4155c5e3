"""Policies that act through the environments' action spaces.

* :mod:`rhpc_env.policies.scripted`: the scripted FDI attacks of ``configs/attacks`` as attacker
  policies;
* :mod:`rhpc_env.policies.reference`: the paper's RHPC defender (the scenario's fixed sigma) and
  the no-attack attacker;
* :mod:`rhpc_env.policies.loader`: a trained Stable-Baselines3 model (``.zip``) as a policy;
* :mod:`rhpc_env.policies.features`: the SB3 features extractor of a constant policy (imports
  torch, so it is not imported here).

Every policy is a callable ``policy(obs) -> action`` on one observation or a batch, with a
``reset()`` to call at each episode start. The top-level ``agents`` package of a checkout
re-exports these names (``agents.X`` and ``agents.<module>.X`` are the same objects); the library
itself never imports it.
"""

from rhpc_env.policies.loader import SB3Policy, detect_algo, load_sb3_policy
from rhpc_env.policies.reference import NoAttack, ReferenceDefender
from rhpc_env.policies.scripted import ScriptedAttackPolicy, scripted_policies

__all__ = [
    "NoAttack",
    "ReferenceDefender",
    "SB3Policy",
    "ScriptedAttackPolicy",
    "detect_algo",
    "load_sb3_policy",
    "scripted_policies",
]
