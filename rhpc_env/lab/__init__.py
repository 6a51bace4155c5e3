"""Experiments on the environment, apart from it: evaluation over policy callables, the paper's
case studies, the stability checks, the cross-checks against pandapower and ANDES, the
benchmarks and the training building blocks. Nothing in :mod:`rhpc_env.envs` (or what it
imports) imports this package."""
