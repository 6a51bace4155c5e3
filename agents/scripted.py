"""Re-export of :mod:`rhpc_env.policies.scripted`: the scripted FDI attacks of
``configs/attacks`` as policies over the attacker's action space."""

from rhpc_env.policies.scripted import ScriptedAttackPolicy, scripted_policies

__all__ = ["ScriptedAttackPolicy", "scripted_policies"]
