"""Re-export of :mod:`rhpc_env.policies.reference`: the paper's RHPC defender (fixed sigma) and
the no-attack attacker."""

from rhpc_env.policies.reference import NoAttack, ReferenceDefender

__all__ = ["NoAttack", "ReferenceDefender"]
