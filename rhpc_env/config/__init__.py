"""Scenario configuration: the schema, its one validator and its loading from YAML.

* :mod:`rhpc_env.config.schema`: the scenario's frozen dataclasses (:class:`ScenarioConfig` and
  its sections), each field's allowed values declared beside it, the rules across fields
  (:func:`validate`) and the scenario's communication graph (:func:`build_graph`);
* :mod:`rhpc_env.config.fields`: the one validator of every config-like object (the scenario,
  the attacks, the env options, the training arguments): ``ranged(default, Rule)`` beside a
  field, :func:`~rhpc_env.config.fields.check` to test them, one error format;
* :mod:`rhpc_env.config.loading`: YAML to dataclasses (:func:`build_dataclass`),
  :func:`load_config` and :func:`scenario_from_dict`;
* :mod:`rhpc_env.config.files`: the packaged ``configs/`` folder and its YAML files.

A bad value raises :class:`ConfigError` (a ``ValueError``; :class:`ConfigTypeError` for a wrong
type, also a ``TypeError``) naming the field and what it must be::

    dgs[1].p_max_mw must be a finite number or None, got str 'big'

Every name is re-exported here: ``from rhpc_env.config import X`` is the public path.
"""

from rhpc_env.config.files import config_dir, packaged_names, read_yaml, resolve_path
from rhpc_env.config.loading import (
    REMOVED_FIELDS,
    build_dataclass,
    load_config,
    scenario_from_dict,
)
from rhpc_env.config.schema import (
    MAX_EPISODE_STEPS,
    N_BUS_CASE33BW,
    AttentionConfig,
    CommConfig,
    ControlConfig,
    DetectorConfig,
    DGConfig,
    DynamicsParams,
    FDIConfig,
    LoadConfig,
    NetworkConfig,
    OUConfig,
    Physics,
    PowerFlowConfig,
    RampConfig,
    ScenarioConfig,
    TertiaryConfig,
    build_graph,
    validate,
)
from rhpc_env.errors import ConfigError, ConfigTypeError

__all__ = [
    "MAX_EPISODE_STEPS",
    "N_BUS_CASE33BW",
    "REMOVED_FIELDS",
    "AttentionConfig",
    "CommConfig",
    "ConfigError",
    "ConfigTypeError",
    "ControlConfig",
    "DGConfig",
    "DetectorConfig",
    "DynamicsParams",
    "FDIConfig",
    "LoadConfig",
    "NetworkConfig",
    "OUConfig",
    "Physics",
    "PowerFlowConfig",
    "RampConfig",
    "ScenarioConfig",
    "TertiaryConfig",
    "build_dataclass",
    "build_graph",
    "config_dir",
    "load_config",
    "packaged_names",
    "read_yaml",
    "resolve_path",
    "scenario_from_dict",
    "validate",
]
