"""Config sections → frozen dataclasses, with errors that name the key."""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from lmee.errors import ConfigError

__all__ = ["check_section", "dataclass_from_section"]


def check_section(section: Any, cls, prefix: str, where: str) -> dict:
    """``section`` as a dict whose keys are all fields of ``cls``; else ConfigError naming
    the first unknown key (``prefix.key``) and the known ones."""
    section = section or {}
    if not isinstance(section, Mapping):
        raise ConfigError(f"{where}: section {prefix!r} must be a mapping")
    known = {f.name for f in dataclasses.fields(cls)}
    for k in section:
        if k not in known:
            raise ConfigError(f"{where}: unknown key {prefix}.{k}; known: {', '.join(sorted(known))}")
    return dict(section)


def dataclass_from_section(cls, section: Any, prefix: str, where: str):
    """Build ``cls`` from a checked section; its own validation errors become ConfigError."""
    values = check_section(section, cls, prefix, where)
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {prefix}: {exc}") from None
