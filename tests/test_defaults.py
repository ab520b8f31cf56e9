"""Defaults have one source each: the schema's defaults agree with the dataclasses and
function signatures that use them, and an installed (non-editable) lmee finds its config."""

from __future__ import annotations

import dataclasses
import inspect
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from lmee.analysis.claims import judge_claims
from lmee.analysis.endpoints import claim_verdict
from lmee.analysis.identify import identify, sensitivity
from lmee.campaign import validate_campaign
from lmee.model.simulation import simulate
from lmee.vision.blob import VisionSettings
from lmee.vision.calibration import CalibrationSettings, MarkerSettings

REPO = Path(__file__).resolve().parents[1]
SCHEMA = REPO / "workflow" / "schemas" / "config.schema.yaml"


def _schema_defaults(section):
    props = yaml.safe_load(SCHEMA.read_text())["properties"][section]["properties"]
    return {k: v["default"] for k, v in props.items() if "default" in v}


def _dataclass_defaults(cls):
    return {f.name: f.default for f in dataclasses.fields(cls)}


def _signature_defaults(fn, names):
    params = inspect.signature(fn).parameters
    return {n: params[n].default for n in names}


@pytest.mark.parametrize("section, cls", [("vision", VisionSettings), ("marker", MarkerSettings),
                                          ("calibration", CalibrationSettings)])
def test_schema_defaults_are_the_dataclass_defaults(section, cls):
    assert _schema_defaults(section) == _dataclass_defaults(cls)


def test_schema_defaults_are_the_functions_defaults():
    claim = _schema_defaults("claim")
    verdict_keys = ("end_point_mm", "floor_mm", "k_sigma")
    assert {k: claim[k] for k in verdict_keys} == _signature_defaults(claim_verdict, verdict_keys)
    judged = ("floor_mm", "k_sigma", "resolution_mm", "s_shape_min_rel")
    assert {k: claim[k] for k in judged} == _signature_defaults(judge_claims, judged)
    assert set(claim) == set(verdict_keys) | set(judged)
    ident = _schema_defaults("identify")
    assert {k: ident[k] for k in ("bootstrap", "determined_within")} == _signature_defaults(
        identify, ("bootstrap", "determined_within"))
    sens = _schema_defaults("sensitivity")
    assert {k: sens[k] for k in ("rel_range", "points")} == _signature_defaults(sensitivity, ("rel_range", "points"))
    top = yaml.safe_load(SCHEMA.read_text())["properties"]
    assert _schema_defaults("simulation")["solver"] == _signature_defaults(simulate, ["solver"])["solver"]
    assert top["protocol_step_deg"]["default"] == _signature_defaults(simulate, ["step_deg"])["step_deg"]


def test_the_paper_campaign_states_only_what_differs_from_the_defaults():
    cfg = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    full = validate_campaign(cfg, SCHEMA)
    for section in ("vision", "marker", "calibration", "simulation", "claim"):
        assert section not in cfg and full[section] == _schema_defaults(section) | (
            {"step_deg": None} if section == "simulation" else {})


@pytest.mark.slow          # a pip build and install (~4 s)
def test_a_non_editable_install_finds_its_defaults(tmp_path):
    """pip install . (a wheel, not the checkout): lmee and the rig find hand.yaml, the rig
    configs and the object dictionary inside the installed packages."""
    py = sys.executable
    # built from a copy of the checkout's files: setuptools writes build/ and *.egg-info beside
    # the sources, and the suite leaves the checkout alone
    src = tmp_path / "src"
    files = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True).stdout.decode()
    for rel in filter(None, files.split("\0")):
        a, b = REPO / rel, src / rel
        b.parent.mkdir(parents=True, exist_ok=True)
        if a.is_symlink():
            b.symlink_to(os.readlink(a))
        elif a.is_file():
            shutil.copy2(a, b)
    subprocess.run([py, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(tmp_path / "site"),
                    str(src)], check=True, timeout=300)
    code = ("import lmee, hardware.rig, hardware.can_hand as c; from lmee.model.params import default_parameter_file as d;"
            "p = d(); assert 'site' in str(p) and p.is_file(), p;"
            "cfg = hardware.rig.load_rig_config('sim'); assert cfg.kind == 'sim';"
            "r = hardware.rig.default_rig_file('lab'); assert 'site' in str(r) and r.is_file(), r;"
            "assert c.DEFAULT_EDS.is_file() and 'site' in str(c.DEFAULT_EDS);"
            "print(lmee.__file__)")
    env = {**os.environ, "PYTHONPATH": str(tmp_path / "site")}
    out = subprocess.run([str(py), "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert str(tmp_path / "site") in out.stdout
