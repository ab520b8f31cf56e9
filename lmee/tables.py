"""Tables: plain CSV that any reader opens, described by a Frictionless ``datapackage.json``.

Every table the project writes is a plain CSV (a header row, then data; no comment lines),
so ``pandas.read_csv(path)``, a spreadsheet or R's ``read.csv`` open it as it is. What a
table is and where it came from lives beside it, in the folder's ``datapackage.json``
(Frictionless Data Package, https://datapackage.org): one resource per table with its
fields (name, type, unit, description) and an ``lmee`` property holding the provenance —
rig, simulated or not, lmee version and code, config hash, and for a pose table the source
run, its grasp angle and basic motion. The descriptor is updated under a lock on its folder, so
parallel workflow jobs writing tables into one folder do not lose each other's entries.

    write_table(df, "results/c/poses/r1.csv", provenance={...}, run={...})
    df = read_table("results/c/poses/r1.csv")
    info = table_info("results/c/poses/r1.csv")        # the resource's "lmee" property
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Any, Mapping

from lmee.errors import InputError
from lmee.files import replace_file

__all__ = ["DESCRIPTOR", "write_table", "read_table", "table_info", "describe_fields", "UNITS"]

DESCRIPTOR = "datapackage.json"

#: column-name suffix → unit (DESIGN.md §4: every column name carries its unit)
UNITS = {"_mm": "mm", "_deg": "deg", "_N": "N", "_mJ": "mJ", "_s": "s", "_ns": "ns", "_px": "px",
         "_MPa": "MPa", "_per_unit": "mm per parameter unit"}

_DESCRIPTIONS = {
    "t_s": "time since the run's start", "frame": "camera frame index", "op": "protocol operation (paper §V)",
    "cycle": "repetition of Operations 3-4", "theta_r_deg": "right joint angle, inward positive",
    "theta_l_deg": "left joint angle, inward positive", "x_mm": "object centre x in the hand frame, from the start",
    "y_mm": "object centre y in the hand frame, from the start", "theta_obj_deg": "object orientation, from the start",
    "area_px": "marker blob area", "ok": "the frame gave a pose", "reason": "why a frame gave no pose",
    "run": "run id", "grasp_angle_deg": "Operation 1 joint angle",
}


def _field_type(dtype) -> str:
    kind = getattr(dtype, "kind", "O")
    return {"b": "boolean", "i": "integer", "u": "integer", "f": "number"}.get(kind, "string")


def describe_fields(table) -> list[dict]:
    """Table Schema fields of a DataFrame: name, type, unit (from the name's suffix), description."""
    fields = []
    for name in table.columns:
        f = {"name": str(name), "type": _field_type(table[name].dtype)}
        unit = next((u for suffix, u in UNITS.items() if str(name).endswith(suffix)), None)
        if unit:
            f["unit"] = unit
        if name in _DESCRIPTIONS:
            f["description"] = _DESCRIPTIONS[name]
        fields.append(f)
    return fields


@contextlib.contextmanager
def _locked(folder: Path):
    """The folder's descriptor updated by one process at a time: an flock on the folder itself
    (no lock file is left beside the tables)."""
    import fcntl

    fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _read_descriptor(path: Path) -> dict:
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: unreadable data package descriptor ({exc})") from None
    return doc if isinstance(doc, dict) else {}


def write_table(table, path, provenance: Mapping[str, Any] | None = None, title: str | None = None,
                float_format: str = "%.9g", **info) -> None:
    """Write ``table`` as plain CSV at ``path`` (atomically) and describe it in the folder's
    ``datapackage.json``; ``provenance`` and ``info`` (e.g. ``run={...}``) go into the
    resource's ``lmee`` property."""
    path = Path(path)
    folder = path.parent
    if not folder.is_dir():
        raise InputError(f"{path}: output directory {folder} does not exist")
    with replace_file(path) as out:
        table.to_csv(out, index=False, float_format=float_format)
    resource = {
        "name": _resource_name(path.name),
        "path": path.name,
        "profile": "tabular-data-resource",
        "format": "csv",
        "mediatype": "text/csv",
        "encoding": "utf-8",
        "schema": {"fields": describe_fields(table), "missingValues": [""]},
        "lmee": {"provenance": dict(provenance or {}), **info},
    }
    if title:
        resource["title"] = title
    descriptor = folder / DESCRIPTOR
    with _locked(folder):
        doc = _read_descriptor(descriptor)
        resources = [r for r in doc.get("resources", [])
                     if isinstance(r, dict) and r.get("path") != path.name and (folder / str(r.get("path"))).exists()]
        resources.append(resource)
        resources.sort(key=lambda r: r["path"])
        doc = {"name": _resource_name(folder.name or "tables"),
               "profile": "tabular-data-package",
               "title": "LMEE tables",
               "description": "Tables written by lmee; each resource's 'lmee' property says where it came from.",
               "resources": resources}
        with replace_file(descriptor) as out:
            out.write(json.dumps(doc, indent=1, sort_keys=False, allow_nan=False, default=str) + "\n")


def _resource_name(filename: str) -> str:
    """A Frictionless resource name: lower case, digits, '-', '_', '.'."""
    stem = filename[:-4] if filename.lower().endswith(".csv") else filename
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in stem.lower()) or "table"


def read_table(path):
    """A table written by :func:`write_table` (or by an older lmee, with '#' lines) as a DataFrame."""
    import pandas as pd

    path = Path(path)
    try:
        with open(path) as f:
            commented = f.read(1) == "#"
        return pd.read_csv(path, comment="#" if commented else None, keep_default_na=False, na_values=[""])
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read table ({exc})") from None


def table_info(path) -> dict:
    """The ``lmee`` property of the table's resource in its folder's ``datapackage.json``
    ({} when it has none). Tables from before the descriptor: the ``# run:`` header line."""
    path = Path(path)
    doc = _read_descriptor(path.parent / DESCRIPTOR)
    for r in doc.get("resources", []):
        if isinstance(r, dict) and r.get("path") == path.name:
            return dict(r.get("lmee") or {})
    try:
        with open(path) as f:
            for line in f:
                if not line.startswith("#"):
                    break
                if line.startswith("# run: "):
                    return {"run": json.loads(line[len("# run: "):])}
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: unreadable table header ({exc})") from None
    return {}
