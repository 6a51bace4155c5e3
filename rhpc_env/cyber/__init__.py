"""The cyber room: the communication layer and its adversary (DESIGN.md 4).

* :mod:`~rhpc_env.cyber.graph`: the communication graph from plain arguments (no config
  import);
* :mod:`~rhpc_env.cyber.channel`: delay, loss and delivery of the freshest packet (the one copy);
* :mod:`~rhpc_env.cyber.attacks`: the scripted false-data injections (one waveform kernel) and
  ``first_attack_step``; :mod:`~rhpc_env.cyber.targets`: the draw of the compromised links;
* :mod:`~rhpc_env.cyber.detectors`: the chi-square, CUSUM and attention detectors.
"""
