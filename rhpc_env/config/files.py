"""Where the packaged YAML lives and how one file is read: the ``configs/`` folder
(:func:`config_dir`), its names (:func:`packaged_names`), a name or a path to a file
(:func:`resolve_path`) and its parsed text (:func:`read_yaml`).

Below the schema and the loading (it imports neither), so that a rule of the schema (a packaged
attack's name) and the attacks, the training arguments and the scripts find the same files.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from rhpc_env.errors import ConfigError

YAML_SUFFIXES = (".yaml", ".yml")
"""What makes a name a path to a YAML file rather than a packaged name."""


def config_dir() -> Path:
    """The packaged ``configs/`` folder, a real directory.

    An install (wheel or editable) maps ``configs/`` to the regular package ``rhpc_env.configs``,
    whose folder this is; a bare source tree on ``sys.path`` has no such package, so there it is
    the ``configs/`` beside ``rhpc_env/``. Anything but a folder on disk (a zip import) raises
    :class:`ConfigError`.
    """
    try:
        folder = resources.files("rhpc_env.configs")
    except ModuleNotFoundError:
        folder = Path(__file__).resolve().parents[2] / "configs"
    if not isinstance(folder, Path) or not folder.is_dir():
        raise ConfigError(f"the packaged configs are not a folder on disk: {folder!r}; "
                          "reinstall rhpc-env or pass YAML paths")
    return folder


def packaged_names(subdir: str = "") -> list[str]:
    """The names (file stems) of the packaged YAML files in ``configs/<subdir>``, sorted."""
    return sorted(p.stem for p in (config_dir() / subdir).glob("*.yaml"))


def resolve_path(name_or_path: str | Path, subdir: str = "") -> Path:
    """A packaged config name (``"islanded"``) or a path to a YAML file."""
    path = Path(name_or_path)
    if path.suffix in YAML_SUFFIXES:
        if not path.is_file():
            raise ConfigError(f"config file {str(path)!r} does not exist")
        return path
    packaged = config_dir() / subdir / f"{name_or_path}.yaml"
    if not packaged.is_file():
        raise ConfigError(f"unknown config {str(name_or_path)!r}; packaged names are "
                          f"{packaged_names(subdir)}")
    return packaged


def read_yaml(path: Path) -> Any:
    """Parse one YAML file; a syntax error becomes a :class:`ConfigError` naming the file."""
    try:
        return yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML: {err}") from err


__all__ = ["YAML_SUFFIXES", "config_dir", "packaged_names", "read_yaml", "resolve_path"]
