"""Config sections → frozen dataclasses, the one way every config is read.

A section is a mapping whose keys must be fields of the dataclass; the dataclass's own
``__post_init__`` validates the values; ``--set KEY=VALUE`` overrides are dotted keys whose
string values are read as YAML scalars. Errors are :class:`ConfigError` naming the file and
the key. (The parameter file, with a value and a provenance per key, is its own format:
:mod:`lmee.model.params`.)
"""

from __future__ import annotations

import copy
import dataclasses
import typing
from typing import Any, Mapping

from lmee.errors import ConfigError

__all__ = ["check_section", "dataclass_from_section", "apply_overrides", "yaml_scalar", "load_yaml"]


def load_yaml(path, what: str = "config", mapping: bool = True, missing_ok: bool = False) -> Any:
    """Read a YAML file, the one way every file is read: a :class:`ConfigError` naming the file
    for an unreadable file (``what`` says which: "rig config", "campaign config", ...) or for
    YAML that does not parse (with its line); ``mapping``: it must be a mapping (an empty file
    is ``{}``); ``missing_ok``: a missing file is ``{}``."""
    from pathlib import Path

    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        if missing_ok:
            return {}
        raise ConfigError(f"{p}: cannot read {what} (no such file)") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read {what} ({exc.strerror or exc})") from None
    return parse_yaml(text, str(p), what, mapping)


def safe_loader():
    """PyYAML's safe loader, its C parser (libyaml) where PyYAML has it: the same documents
    (the resolver is the same Python; every YAML file of the project is checked to load the
    same) 5–8× faster — the config schema is read by every command and workflow job."""
    import yaml

    return getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def parse_yaml(text: str, where: str, what: str = "config", mapping: bool = True) -> Any:
    """YAML text (a file's, or a body sent to ``lmee serve``), as :func:`load_yaml` reads it:
    errors name ``where``."""
    import yaml

    try:
        data = yaml.load(text, Loader=safe_loader())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{where}: not valid YAML{at}") from None
    if mapping:
        data = {} if data is None else data
        if not isinstance(data, dict):
            raise ConfigError(f"{where}: a {what} is a mapping of keys, got {type(data).__name__}")
    return data


def yaml_scalar(value: Any, key: str) -> Any:
    """A ``--set`` string read as YAML (``"120"`` → 120, ``"true"`` → True); others as they are."""
    if not isinstance(value, str):
        return value
    import yaml
    try:
        return yaml.load(value, Loader=safe_loader())
    except yaml.YAMLError:
        raise ConfigError(f"--set {key}={value!r}: not a valid value") from None


def apply_overrides(data: Mapping | None, overrides: Mapping[str, Any] | None) -> dict:
    """A deep copy of ``data`` with dotted ``overrides`` set (sections created as needed)."""
    out = copy.deepcopy(dict(data or {}))
    for key, value in (overrides or {}).items():
        parts = key.split(".")
        cur = out
        for p in parts[:-1]:
            nxt = cur.get(p)
            if nxt is None:
                nxt = cur[p] = {}
            if not isinstance(nxt, dict):
                raise ConfigError(f"--set {key}: {p} is not a section")
            cur = nxt
        cur[parts[-1]] = yaml_scalar(value, key)
    return out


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


def _as_declared(cls, values: dict) -> dict:
    """An integer given for a float field becomes a float (YAML's ``50`` for ``50.0``)."""
    hints = typing.get_type_hints(cls)
    out = dict(values)
    for k, v in values.items():
        if hints.get(k) is float and isinstance(v, int) and not isinstance(v, bool):
            out[k] = float(v)
    return out


def dataclass_from_section(cls, section: Any, prefix: str, where: str):
    """Build ``cls`` from a checked section; its own validation errors become ConfigError."""
    values = _as_declared(cls, check_section(section, cls, prefix, where))
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        msg = str(exc)
        raise ConfigError(f"{where}: {msg if msg.startswith(prefix) else f'{prefix}: {msg}'}") from None
