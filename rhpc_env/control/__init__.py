"""The control room: the secondary controller, the defender (DESIGN.md 3).

* :mod:`~rhpc_env.control.attention`: the multi-scale attention scores and weights;
* :mod:`~rhpc_env.control.predictor`: the hold and LSTM estimates of lost packets;
* :mod:`~rhpc_env.control.protocols`: RHPC, traditional, W-MSR and median, the SCADA
  reference update and the activation.
"""
