"""The grid room: the physical network and what flows in it (DESIGN.md 2, 2b).

* :mod:`~rhpc_env.grid.network`: the feeder as a fresh pandapower net (``make_net``);
* :mod:`~rhpc_env.grid.dispatch`: the tertiary setpoints and the standardisation of outputs
  into the increments x and back;
* :mod:`~rhpc_env.grid.loads`: the load fluctuation profiles and their spreading over buses;
* :mod:`~rhpc_env.grid.physics`: the one ``Physics`` interface (quasi-static, dynamic) and its
  one result type ``GridResult``;
* :mod:`~rhpc_env.grid.powerflow` and :mod:`~rhpc_env.grid.dynamics`: the two models behind it.
"""
