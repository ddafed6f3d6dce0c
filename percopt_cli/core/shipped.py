"""The configs that ship with the package: ``pc.load_config("paper")``, ``percopt config init``.

The wheel carries ``configs/`` as package data (``percopt_cli/configs``); a source checkout
reads the repository's ``configs/``. A name is a file stem: ``roundabout``, ``paper``,
``certified``, and the sweeps as ``sweeps/noise``, ``sweeps/tau_eta``.
"""

from __future__ import annotations

from pathlib import Path

from percopt_cli.core.errors import ConfigError

__all__ = ["config_dir", "shipped_names", "shipped_path", "is_shipped_name", "resolve"]


def config_dir() -> Path:
    """The folder of the shipped configs (the package's data, else the source tree's ``configs/``)."""
    packaged = Path(__file__).resolve().parent.parent / "configs"
    if (packaged / "schema.json").is_file():
        return packaged
    return Path(__file__).resolve().parents[2] / "configs"


def shipped_names() -> list[str]:
    """Every shipped config by name, experiments first, then sweeps (``sweeps/NAME``)."""
    root = config_dir()
    names = sorted(p.stem for p in root.glob("*.yaml"))
    return names + sorted(f"sweeps/{p.stem}" for p in (root / "sweeps").glob("*.yaml"))


def is_shipped_name(text: str) -> bool:
    """True for a bare name (no suffix, no folder other than ``sweeps/``) that names a shipped config."""
    return not text.endswith((".yaml", ".yml")) and text in shipped_names()


def shipped_path(name: str) -> Path:
    """The file of a shipped config; ConfigError listing the names for an unknown one."""
    if name not in shipped_names():
        raise ConfigError(f"no shipped config named {name!r}; the names are: {', '.join(shipped_names())}")
    return config_dir() / f"{name}.yaml"


def resolve(path: str | Path | None) -> str | Path | None:
    """What ``load_config`` reads for ``path``: a shipped config's file for its bare name, else ``path``.

    A bare word (no ``/``, no ``.``) that is neither a file nor a shipped name is a ConfigError
    that lists the names."""
    if isinstance(path, str) and is_shipped_name(path):
        return shipped_path(path)
    if isinstance(path, str) and "/" not in path and "." not in path and not Path(path).exists():
        raise ConfigError(f"{path}: no such file, and no shipped config of that name "
                          f"(the names: {', '.join(shipped_names())})")
    return path
