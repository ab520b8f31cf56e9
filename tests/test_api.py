"""The public Python API for reanalysis (issue 41): ``lmee.runs`` and ``lmee.open_run`` on runs
recorded by the simulated rig (finished, unfinished, archived, format v1/v2), the tables
against the CLI's, and the notebook example docs/examples/reanalyse.py run as a script."""

from __future__ import annotations

import io
import os
import runpy
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from runs import assert_is_figure

import lmee
from lmee.errors import InputError

REPO = Path(__file__).resolve().parents[1]
ANGLES = (2.4, 7.2)


@pytest.fixture(scope="module")
def archive(tmp_path_factory):
    """Two runs of the simulated rig at coarse steps, catalogued; plus an unfinished copy."""
    from hardware.rig import load_rig_config, run_protocol
    from lmee.catalog import Catalog, run_files

    d = tmp_path_factory.mktemp("api")
    runs = d / "runs"
    runs.mkdir()
    for g in ANGLES:
        cfg = load_rig_config("sim", overrides={"can.channel": f"api-{os.getpid()}-{g}", "sim.speed": 200,
                                                "sim.seed": 4, "sim.bad_frame_rate": 0, "camera.frame_every_steps": 3})
        run_protocol(cfg, runs / f"g{g}deg_r1.mcap", g, step_deg=2.0)
    catalog = f"sqlite:///{d / 'catalog.sqlite'}"
    Catalog(catalog).index(run_files([str(runs)]))
    return {"dir": d, "runs": runs, "catalog": catalog}


def test_runs_finds_by_the_cli_filters_and_refuses_as_the_cli_does(archive):
    found = lmee.runs("state=complete", catalog=archive["catalog"])
    assert isinstance(found, pd.DataFrame) and sorted(found.grasp_angle_deg) == list(ANGLES)
    assert list(lmee.runs("grasp_angle_deg>5", catalog=archive["catalog"]).run_id) == \
        [r for r, g in zip(found.run_id, found.grasp_angle_deg) if g > 5]
    assert lmee.runs("campaign=nothing", catalog=archive["catalog"]).empty
    with pytest.raises(InputError, match="grasp_angle_dge"):
        lmee.runs("grasp_angle_dge>5", catalog=archive["catalog"])
    with pytest.raises(InputError):
        lmee.runs(catalog=str(archive["dir"] / "no-such.sqlite"))


def test_a_run_opens_as_tables_equal_to_the_cli_s(archive, tmp_path):
    from lmee.cli import main

    path = archive["runs"] / "g2.4deg_r1.mcap"
    run = lmee.open_run(path)
    md = run.metadata
    assert md["run"]["grasp_angle_deg"] == 2.4 and md["rig"]["kind"] == "sim" and "parameters" in md["hand"]
    poses = run.poses()
    out = tmp_path / "p.csv"
    with redirect_stdout(io.StringIO()):
        assert main(["extract", str(path), "-o", str(out)]) == 0
    # the same table as the file lmee extract writes, as pandas reads both
    pd.testing.assert_frame_equal(pd.read_csv(io.StringIO(poses.to_csv(index=False))), pd.read_csv(out))
    joints, events = run.joint_states(), run.events()
    assert (joints.t_s.diff().dropna() >= 0).all() and {"theta_r_deg", "theta_l_deg"} <= set(joints)
    assert events.kind.iloc[0] == "run_start" and events.kind.iloc[-1] == "run_end"
    frames = list(run.frames())
    assert len(frames) == len(poses) and frames[0][1].dtype == np.uint8 and frames[0][1].ndim == 2
    truth = run.truth()
    assert len(truth) >= len(poses) and {"x_mm", "y_mm", "theta_obj_deg"} <= set(truth)
    # the same tables from an unfinished copy (cut before its summary) and an archived one (v4)
    cut = tmp_path / "g2.4deg_r1.part.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.98)])
    part = lmee.open_run(cut)
    assert not part.complete and 0 < len(part.poses()) <= len(poses)
    with redirect_stdout(io.StringIO()):
        assert main(["archive", str(path), "-o", str(tmp_path / "arch")]) == 0
    arch = lmee.open_run(tmp_path / "arch" / path.name)
    pd.testing.assert_frame_equal(arch.poses(), poses)
    with pytest.raises(InputError, match="no such run file"):
        lmee.open_run(tmp_path / "nothing.mcap")


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_older_run_files_open_too(version):
    run = lmee.open_run(REPO / "tests" / "data" / f"lmee-run-{version}.mcap")
    poses = run.poses()
    want = pd.read_csv(REPO / "tests" / "data" / f"lmee-run-{version}.poses.csv", comment="#")
    assert len(poses) == len(want) and np.allclose(poses.x_mm, want.x_mm, equal_nan=True)


def test_the_notebook_example_runs_and_draws_fig_9(archive, tmp_path, monkeypatch):
    example = REPO / "docs" / "examples" / "reanalyse.py"
    assert example.read_text().count("# %%") >= 5                  # cells, for Jupyter and VS Code
    monkeypatch.setenv("LMEE_CATALOG", archive["catalog"])
    monkeypatch.setenv("LMEE_EXAMPLE_FIGURE", str(tmp_path / "fig9.png"))
    monkeypatch.chdir(tmp_path)
    out = io.StringIO()
    with redirect_stdout(out):
        ns = runpy.run_path(str(example), run_name="__main__")
    assert_is_figure(tmp_path / "fig9.png")
    ends, verdict = ns["ends"], ns["verdict"]
    assert set(ends.run) == set(ns["found"].run_id) and np.isfinite(ends.exp_x_mm).sum() >= 10
    assert abs(verdict.mean_abs_x_mm - 28) < 2 and verdict.reason in out.getvalue()
    # the figure is the end points: both signs, near ±28 mm, at both grasp angles
    m = ends[ends.op.isin([2, 3, 4])]
    assert (m.exp_x_mm > 20).any() and (m.exp_x_mm < -20).any() and set(m.grasp_angle_deg) == set(ANGLES)


def test_the_public_names_are_the_documented_ones():
    doc = (REPO / "docs" / "reference" / "api.md").read_text()
    for name in lmee.__all__:
        if name != "__version__":
            assert getattr(lmee, name) is not None and f"lmee.{name}" in doc, name
    with pytest.raises(AttributeError):
        lmee.RunReader                                              # internal, not in the namespace


@pytest.mark.slow          # two fits and two extractions: make test (the example stays in test-fast)
def test_identify_from_runs_is_lmee_identify_from_their_pose_tables(archive, tmp_path):
    from lmee.cli import main

    runs = [lmee.open_run(archive["runs"] / f"g{g}deg_r1.mcap") for g in ANGLES]
    fit = lmee.identify(runs, ["hand.L_mm"], bootstrap=0, profile=False)
    tables = []
    for run in runs:
        out = tmp_path / run.path.name.replace(".mcap", ".csv")
        with redirect_stdout(io.StringIO()):
            assert main(["extract", str(run.path), "-o", str(out)]) == 0
        tables.append(str(out))
    with redirect_stdout(io.StringIO()):
        assert main(["identify", *tables, "--params", "hand.L_mm", "--bootstrap", "0", "--no-profile",
                     "-o", str(tmp_path / "fit.json")]) == 0
    import json

    cli = json.loads((tmp_path / "fit.json").read_text())
    assert fit.estimate["hand.L_mm"] == pytest.approx(cli["fit"]["estimate"]["hand.L_mm"], abs=1e-6)  # its CSV: rounded
    assert sorted(fit.runs) == ["g2.4deg_r1", "g7.2deg_r1"] and len(cli["fit"]["runs"]) == 2
    assert fit.goodness["dof"] == cli["fit"]["goodness"]["dof"]
