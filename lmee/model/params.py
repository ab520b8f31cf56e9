"""Hand and object parameters: frozen dataclasses built once from validated config.

The parameter file (``config/hand.yaml`` by default) holds, for every key, a value and
its provenance::

    hand:
      a_mm: {value: 20.0, provenance: paper, source: "§VI-A, fingertip diameter 40 mm"}

A bare number is accepted too. Keys are the dotted names used everywhere else
(``hand.L_mm``), and ``--set hand.L_mm=85`` overrides one without editing files.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping

from lmee.errors import ConfigError

__all__ = [
    "ConfigError",
    "HandParams",
    "ObjectParams",
    "Params",
    "PARAMETER_KEYS",
    "PROVENANCES",
    "default_parameter_file",
    "load_params",
    "params_from_mapping",
    "parse_overrides",
    "with_overrides",
]

PROVENANCES = ("paper", "measured", "assumed", "calibrated")


@dataclass(frozen=True)
class HandParams:
    """The two-finger hand (paper Fig. 2, Table I).

    Attributes
    ----------
    a_mm : fingertip radius a.
    L_mm : finger length L (foot to fingertip origin along the finger).
    W_fi_mm : half the distance between the finger feet, W_fi.
    d_fi_mm : half the finger thickness, d_fi (offset of the fingertip origin).
    E_MPa : Young's modulus of the fingertip material.
    """

    a_mm: float
    L_mm: float
    W_fi_mm: float
    d_fi_mm: float
    E_MPa: float


@dataclass(frozen=True)
class ObjectParams:
    """The grasped rectangular object.

    Attributes
    ----------
    W_mm : object width W_obj between the two contact faces.
    w_mm, h_mm : centre of gravity G in the object frame Σ_obj (origin C).
    """

    W_mm: float
    w_mm: float = 0.0
    h_mm: float = 0.0


@dataclass(frozen=True)
class Params:
    """Everything the LMEE model needs, plus where each value came from."""

    hand: HandParams
    object: ObjectParams
    provenance: Mapping[str, str] = dataclasses.field(default_factory=dict, compare=False)

    def get(self, key: str) -> float:
        """Value of a dotted key such as ``"hand.L_mm"``."""
        section, name = _split_key(key)
        return float(getattr(getattr(self, section), name))

    def as_dict(self) -> dict[str, float]:
        """Flat ``{dotted key: value}`` of all parameters."""
        return {k: self.get(k) for k in PARAMETER_KEYS}


PARAMETER_KEYS: tuple[str, ...] = tuple(
    [f"hand.{f.name}" for f in dataclasses.fields(HandParams)]
    + [f"object.{f.name}" for f in dataclasses.fields(ObjectParams)]
)


def _split_key(key: str) -> tuple[str, str]:
    if key not in PARAMETER_KEYS:
        raise ConfigError(f"unknown parameter key {key!r}; known keys: {', '.join(PARAMETER_KEYS)}")
    section, name = key.split(".", 1)
    return section, name


def default_parameter_file() -> Path:
    """The default parameters: ``config/hand.yaml``, shipped in the package as
    ``lmee/defaults/hand.yaml`` (a link to it in a checkout, a copy in an installed wheel)."""
    from importlib.resources import files
    return Path(str(files("lmee") / "defaults" / "hand.yaml"))


def _as_float(value: Any, where: str) -> float:
    if isinstance(value, bool):
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: expected a number, got {value!r}") from None
    if not math.isfinite(x):
        raise ConfigError(f"{where}: expected a finite number, got {value!r}")
    return x


def _validate(values: Mapping[str, float], where: str) -> None:
    positive = ("hand.a_mm", "hand.L_mm", "hand.W_fi_mm", "hand.E_MPa", "object.W_mm")
    for key in positive:
        if values[key] <= 0:
            raise ConfigError(f"{where}: {key} must be > 0, got {values[key]:g}")
    if values["hand.d_fi_mm"] < 0:
        raise ConfigError(f"{where}: hand.d_fi_mm must be >= 0, got {values['hand.d_fi_mm']:g}")
    if abs(values["object.w_mm"]) >= values["object.W_mm"] / 2:
        raise ConfigError(f"{where}: object.w_mm must lie inside the object, |w| < W/2 = "
                          f"{values['object.W_mm'] / 2:g}, got {values['object.w_mm']:g}")


def params_from_mapping(data: Mapping[str, Any], where: str = "parameters") -> Params:
    """Build :class:`Params` from a nested mapping as read from a parameter file.

    Every key of :data:`PARAMETER_KEYS` must be present; unknown keys are an error.
    Each value is a number or a mapping ``{value, provenance, source}``.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a mapping with sections 'hand' and 'object'")
    values: dict[str, float] = {}
    provenance: dict[str, str] = {}
    for section, entries in data.items():
        if section not in ("hand", "object"):
            raise ConfigError(f"{where}: unknown section {section!r}; expected 'hand' and 'object'")
        if not isinstance(entries, Mapping):
            raise ConfigError(f"{where}: section {section!r} must be a mapping")
        for name, entry in entries.items():
            key = f"{section}.{name}"
            if key not in PARAMETER_KEYS:
                raise ConfigError(f"{where}: unknown parameter key {key!r}")
            if isinstance(entry, Mapping):
                if "value" not in entry:
                    raise ConfigError(f"{where}: {key} has no 'value'")
                extra = sorted(set(entry) - {"value", "provenance", "source"})
                if extra:
                    raise ConfigError(f"{where}: {key} has unknown field(s) {', '.join(map(str, extra))}; "
                                      "expected value, provenance, source")
                prov = entry.get("provenance", "assumed")
                if prov not in PROVENANCES:
                    raise ConfigError(f"{where}: {key}.provenance must be one of "
                                      f"{', '.join(PROVENANCES)}, got {prov!r}")
                provenance[key] = prov
                entry = entry["value"]
            values[key] = _as_float(entry, f"{where}: {key}")
    missing = [k for k in PARAMETER_KEYS if k not in values]
    if missing:
        raise ConfigError(f"{where}: missing parameter(s) {', '.join(missing)}")
    _validate(values, where)
    return _build(values, provenance)


def _build(values: Mapping[str, float], provenance: Mapping[str, str]) -> Params:
    hand = HandParams(**{k.split(".", 1)[1]: v for k, v in values.items() if k.startswith("hand.")})
    obj = ObjectParams(**{k.split(".", 1)[1]: v for k, v in values.items() if k.startswith("object.")})
    return Params(hand=hand, object=obj, provenance=dict(provenance))


def load_params(path: str | Path | None = None,
                overrides: Mapping[str, Any] | None = None) -> Params:
    """Read a parameter file (default :func:`default_parameter_file`) and apply overrides.

    Raises
    ------
    ConfigError : the file is missing or unreadable, or a key or value is wrong.
    """
    from lmee.config import load_yaml

    p = Path(path) if path is not None else default_parameter_file()
    data = load_yaml(p, "parameter file", mapping=False)
    params = params_from_mapping(data, where=str(p))
    return with_overrides(params, overrides or {})


def with_overrides(params: Params, overrides: Mapping[str, Any]) -> Params:
    """A copy of ``params`` with dotted keys replaced; provenance becomes 'assumed'."""
    if not overrides:
        return params
    values = params.as_dict()
    provenance = dict(params.provenance)
    for key, raw in overrides.items():
        _split_key(key)
        values[key] = _as_float(raw, f"--set {key}")
        provenance[key] = "assumed"
    _validate(values, "--set")
    return _build(values, provenance)


def parse_overrides(items: Iterable[str]) -> dict[str, str]:
    """Parse ``KEY=VALUE`` strings (the CLI's ``--set``) into a dict."""
    out: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. hand.L_mm=85")
        out[key] = value.strip()
    return out
