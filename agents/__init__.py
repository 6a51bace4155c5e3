"""Policies that act through the environments' action spaces (re-exported from
:mod:`rhpc_env.policies`, where they live, so that scripts and saved models that name
``agents.X`` or ``agents.<module>.X`` keep working; these are the same objects).

* :mod:`agents.scripted`: the scripted FDI attacks of ``configs/attacks`` as attacker policies;
* :mod:`agents.reference`: the paper's RHPC defender (the scenario's fixed sigma) and the
  no-attack attacker;
* :mod:`agents.loader`: a trained Stable-Baselines3 model (``.zip``) as a policy;
* :mod:`agents.policies`: the SB3 features extractor of a constant policy.

Every policy is a callable ``policy(obs) -> action`` on one observation or a batch, with a
``reset()`` to call at each episode start.
"""

from rhpc_env.policies import (
    NoAttack,
    ReferenceDefender,
    SB3Policy,
    ScriptedAttackPolicy,
    detect_algo,
    load_sb3_policy,
    scripted_policies,
)

__all__ = [
    "NoAttack",
    "ReferenceDefender",
    "SB3Policy",
    "ScriptedAttackPolicy",
    "detect_algo",
    "load_sb3_policy",
    "scripted_policies",
]
