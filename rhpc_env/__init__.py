"""rhpc-env: an RL environment for resilient hierarchical power control of GFL/GFM microgrids."""

from rhpc_env.config import ConfigError, ScenarioConfig, load_config

__all__ = ["ConfigError", "ScenarioConfig", "load_config"]
__version__ = "0.1.0"
