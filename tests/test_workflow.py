"""The Snakemake workflow: dry run, lint, config validation, a reduced campaign end to end,
reruns, the HTML report, reanalysis of archives through a non-local executor."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
SNAKEMAKE = [sys.executable, "-m", "snakemake"]


def smk(*args, check=True, timeout=600):
    p = subprocess.run([*SNAKEMAKE, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout)
    if check and p.returncode != 0:
        raise AssertionError(f"snakemake {' '.join(args)} failed ({p.returncode}):\n{p.stdout[-3000:]}\n{p.stderr[-5000:]}")
    return p


def write_config(path: Path, **cfg) -> Path:
    path.write_text(yaml.safe_dump(cfg))
    return path


def jobs_of(dry_run_output: str) -> dict:
    out, on = {}, False
    for line in dry_run_output.splitlines():
        if line.startswith("job ") and "count" in line:
            on = True
            continue
        if on:
            parts = line.split()
            if len(parts) == 2 and parts[1].isdigit():
                if parts[0] == "total":
                    break
                out[parts[0]] = int(parts[1])
    return out


def test_dry_run_of_the_paper_campaign_and_lint():
    p = smk("-n", "--profile", "workflow/profiles/default", "--directory", str(REPO))
    assert "This was a dry-run" in p.stdout or "Nothing to be done" in p.stdout
    smk("--lint")


def test_a_broken_config_fails_before_any_job_naming_the_key(tmp_path):
    for bad, key in (({"grasp_angles_deg": [2.4, "x"]}, "grasp_angles_deg[1]"),
                     ({"vision": {"treshold": 100}}, "vision.treshold"),
                     ({"frame_every_steps": 0}, "frame_every_steps"),
                     ({"claim": {"end_point_mm": -1}}, "claim.end_point_mm")):
        cfg = write_config(tmp_path / "bad.yaml", campaign="broken", results=str(tmp_path / "results"), **bad)
        p = smk("--profile", "workflow/profiles/default", "--configfile", str(cfg), check=False)
        assert p.returncode != 0
        assert key in p.stderr, p.stderr[-2000:]
        assert not (tmp_path / "results").exists()


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    d = tmp_path_factory.mktemp("wf")
    cfg = write_config(d / "ci.yaml", campaign="ci", results=str(d / "results"), rig="sim",
                       rig_set={"sim.speed": 50, "can.channel": "lmee-wf-test", "sim.seed": 3},
                       grasp_angles_deg=[2.4, 7.2], repetitions=1, protocol_step_deg=1.0, frame_every_steps=1)
    smk("--profile", "workflow/profiles/default", "--configfile", str(cfg))
    return cfg, d / "results" / "ci"


def test_reduced_campaign_outputs(campaign):
    _, out = campaign
    doc = json.loads((out / "endpoints.json").read_text())
    claim = doc["claim"]
    assert doc["provenance"]["rig"] == "sim" and doc["provenance"]["simulated"] is True
    for k in ("mean_abs_x_mm", "spread_mm", "tolerance_mm", "holds"):
        assert k in claim
    # the claim's numbers, recomputed here by hand from the end points in the same file
    ends = pd.DataFrame(doc["ends"])
    manip = ends[[(o, c) in {(2, 1), (3, 1), (4, 1), (3, 2), (4, 2), (3, 3), (4, 3)}
                  for o, c in zip(ends["op"], ends["cycle"])]]
    assert len(manip) == 7 * 2
    assert claim["mean_abs_x_mm"] == pytest.approx(float(np.mean(np.abs(manip["exp_x_mm"]))), abs=1e-12)
    spread = max(float(np.ptp(g.groupby("grasp_angle_deg")["exp_x_mm"].mean())) for _, g in manip.groupby(["op", "cycle"]))
    assert claim["spread_mm"] == pytest.approx(spread, abs=1e-12)
    assert claim["end_point_mm"] == 28.0 and claim["statement"].startswith("the manipulation end points agree at "
                                                                           "about ±28 mm")
    # the twin's end points are those README reports (28.0-28.1 mm, spread well under 0.1 mm): it holds
    assert 27.9 < claim["mean_abs_x_mm"] < 28.2 and claim["spread_mm"] < 0.1 and claim["tolerance_mm"] == 1.0
    assert claim["holds"] is True
    md = (out / "endpoints.md").read_text()
    assert "SIMULATED" in md and doc["provenance"]["config_hash"] in md
    comp = pd.read_csv(out / "comparison.csv")
    assert set(comp["run"]) == {"g2.4deg_r1", "g7.2deg_r1"}
    assert (comp["rms_x_mm"].dropna() < 5).all() and (comp["force_max_N"] > 0).all()
    acc = pd.read_csv(out / "accuracy.csv")
    assert (acc["max_x_mm"] < 0.2).all() and (acc["max_theta_obj_deg"] < 0.2).all()
    for f in ("fig8.png", "fig8.pdf", "fig9.png", "appendix.png"):
        assert (out / f).stat().st_size > 20_000, f
    summary = (out / "summary.md").read_text()
    assert "SIMULATED" in summary
    assert "the claim **survives**" in summary and "No run was suspended" in summary
    fit = json.loads((out / "fit.json").read_text())
    assert set(fit["fit"]["estimate"]) == {"hand.L_mm", "hand.d_fi_mm"}
    for run in fit["fit"]["residual_rms"]:                   # each run's residual and own fit are shown
        assert f"| {run} | " in summary
    # the twin has the configured hand: L is found within the bias README reports (+0.2 mm)
    assert fit["configured"]["hand.L_mm"] == pytest.approx(81.99)
    assert abs(fit["fit"]["estimate"]["hand.L_mm"] - 81.99) < 0.6, fit["fit"]["estimate"]
    assert (out / "tornado.png").stat().st_size > 20_000
    sens = pd.read_csv(out / "sensitivity.csv").set_index("key")
    assert sens.loc["hand.L_mm", "d_mean_abs_x_per_unit"] > 0
    # every table opens with a plain pandas.read_csv; each folder's descriptor validates and
    # says where its tables came from
    from frictionless import validate
    for folder in (out, out / "poses", out / "sim", out / "sim" / "fitted", out / "truth"):
        for f in folder.glob("*.csv"):
            assert len(pd.read_csv(f)) > 0, f
        report = validate(str(folder / "datapackage.json"))
        assert report.valid, (folder, report.flatten(["type", "note"]))
    from lmee.tables import table_info
    info = table_info(out / "poses" / "g2.4deg_r1.csv")
    assert info["provenance"]["simulated"] is True and info["run"]["grasp_angle_deg"] == 2.4
    assert info["run"]["protocol_step_deg"] == 1.0 and info["provenance"]["source_run"].endswith("g2.4deg_r1.mcap")


def test_rerun_does_nothing_and_a_vision_change_never_reacquires(campaign, tmp_path):
    cfg, _ = campaign
    p = smk("-n", "--profile", "workflow/profiles/default", "--configfile", str(cfg))
    assert "Nothing to be done" in p.stdout
    changed = yaml.safe_load(cfg.read_text())
    changed["vision"] = {"threshold": 120}
    c2 = write_config(tmp_path / "vision.yaml", **changed)
    jobs = jobs_of(smk("-n", "--profile", "workflow/profiles/default", "--configfile", str(c2)).stdout)
    assert "acquire" not in jobs and "simulate" not in jobs
    assert {"extract", "compare", "figures", "summary", "identify"} <= set(jobs)
    assert "sensitivity" not in jobs              # depends on the parameters only


def test_a_change_of_lmee_code_reruns_the_analysis_never_the_acquisition(campaign, tmp_path):
    """Outputs say which lmee made them (a code fingerprint in the provenance line); after
    a change to lmee every analysis rule reruns, and no run is re-recorded. In a copy of the
    workflow with its metadata (mtimes kept), so the repository is untouched."""
    cfg, out = campaign
    from lmee.campaign import code_fingerprint

    assert f"(code {code_fingerprint(REPO / 'lmee')})" in (out / "summary.md").read_text()
    copy = tmp_path / "repo"
    copy.mkdir()
    for name in ("Snakefile", "workflow", "config", "lmee", ".snakemake"):
        src = REPO / name
        (shutil.copytree(src, copy / name, symlinks=True, ignore=shutil.ignore_patterns("__pycache__", "conda*"))
         if src.is_dir() else shutil.copy2(src, copy / name))

    def dry():
        p = subprocess.run([*SNAKEMAKE, "-n", "--profile", "workflow/profiles/default", "--configfile", str(cfg)],
                           cwd=copy, capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, p.stderr[-3000:]
        return p.stdout

    assert "Nothing to be done" in dry()                       # the copy sees the same state
    with open(copy / "lmee" / "analysis.py", "a") as f:
        f.write("\n# a change\n")
    jobs = jobs_of(dry())
    assert "acquire" not in jobs
    assert {"extract", "truth", "simulate", "compare", "figures", "identify", "summary"} <= set(jobs)


def test_interrupted_campaign_resumes_with_only_the_missing_run(campaign, tmp_path):
    cfg, out = campaign
    more = yaml.safe_load(cfg.read_text())
    more["grasp_angles_deg"] = [2.4, 4.8, 7.2]
    c2 = write_config(tmp_path / "more.yaml", **more)
    jobs = jobs_of(smk("-n", "--profile", "workflow/profiles/default", "--configfile", str(c2)).stdout)
    assert jobs.get("acquire") == 1 and jobs.get("simulate") == 1 and jobs.get("extract") == 1


def test_html_report(campaign):
    cfg, out = campaign
    report = out / "report.html"
    smk("--profile", "workflow/profiles/default", "--configfile", str(cfg), "--report", str(report))
    html = report.read_text()
    doc = json.loads((out / "endpoints.json").read_text())
    assert report.stat().st_size > 200_000
    assert "SIMULATED" in html and doc["provenance"]["config_hash"] in html
    assert "fig8.png" in html and "fig9.png" in html and "endpoints" in html
    # the first page states the verdict and its numbers, not only a pointer to the summary
    assert "Verdict: the claim holds" in html and f"{doc['claim']['mean_abs_x_mm']:.2f} mm" in html
    for run in ("g2.4deg_r1", "g7.2deg_r1"):                 # a contact sheet per run
        assert (out / "frames" / f"{run}.png").stat().st_size > 50_000 and f"{run}.png" in html


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_reanalysis_of_archives_through_a_cluster_executor(campaign, tmp_path):
    _, out = campaign
    archive = tmp_path / "archive"
    archive.mkdir()
    for f in sorted((out / "runs").glob("*.mcap")):
        shutil.copy(f, archive / f.name)
    (archive / "broken.mcap").write_bytes(b"\x89MCAP0\r\n" + os.urandom(3000))
    before = {f.name: _sha(f) for f in archive.iterdir()}
    cfg = write_config(tmp_path / "re.yaml", campaign="re", results=str(tmp_path / "results"),
                       archive={"runs": [str(archive / "*.mcap")]}, vision={"threshold": 110})
    p = smk("--executor", "cluster-generic", "--cluster-generic-submit-cmd", "bash workflow/scripts/local_submit.sh",
            "--jobs", "4", "--keep-going", "--latency-wait", "10", "--configfile", str(cfg), check=False, timeout=900)
    res = tmp_path / "results" / "re"
    assert p.returncode != 0                                     # the broken file's job failed ...
    assert (res / "poses" / "g2.4deg_r1.csv").exists() and (res / "poses" / "g7.2deg_r1.csv").exists()
    assert not (res / "poses" / "broken.csv").exists()
    log = (res / "logs" / "extract" / "broken.log").read_text()
    assert "broken.mcap" in log and "unreadable MCAP header" in log and "Traceback" not in log
    assert "rule acquire" not in p.stdout + p.stderr
    assert {f.name: _sha(f) for f in archive.iterdir()} == before   # nothing recorded was touched
    # ... and without it the reanalysis completes, with its own verdict
    (archive / "broken.mcap").unlink()
    smk("--executor", "cluster-generic", "--cluster-generic-submit-cmd", "bash workflow/scripts/local_submit.sh",
        "--jobs", "4", "--latency-wait", "10", "--configfile", str(cfg), timeout=900)
    doc = json.loads((res / "endpoints.json").read_text())
    assert doc["provenance"]["rig"] == "archive" and "holds" in doc["claim"]
    assert not (res / "accuracy.csv").exists()


def _slurm_missing() -> str | None:
    """Why the SLURM test cannot run here (None: it can)."""
    if shutil.which("sinfo") is None or shutil.which("sacct") is None:
        return "no SLURM here (sinfo/sacct not found; ci/slurm-up.sh brings up a one-node cluster)"
    try:
        p = subprocess.run(["sinfo", "-h", "-o", "%a %t"], capture_output=True, text=True, timeout=20)
    except subprocess.TimeoutExpired:
        return "sinfo did not answer within 20 s"
    if p.returncode != 0 or not any(line.split()[:1] == ["up"] for line in p.stdout.splitlines()):
        return f"sinfo shows no partition up: {(p.stdout + p.stderr).strip()[:200]}"
    try:
        import snakemake_executor_plugin_slurm  # noqa: F401
    except ImportError:
        return "snakemake-executor-plugin-slurm is not installed (pip install -e '.[cluster]')"
    return None


@pytest.mark.slurm
def test_reanalysis_through_a_real_slurm_equals_the_local_one(campaign, tmp_path):
    """The archive reanalysis through workflow/profiles/slurm on a real SLURM: every analysis
    job is a SLURM job that sacct shows COMPLETED, and the outputs equal the local run's.
    On CI (LMEE_REQUIRE_SLURM=1) a missing cluster fails instead of skipping."""
    import re
    import time

    why = _slurm_missing()
    if why:
        if os.environ.get("LMEE_REQUIRE_SLURM"):
            pytest.fail(f"LMEE_REQUIRE_SLURM is set but {why}")
        pytest.skip(why)
    _, out = campaign
    archive = tmp_path / "archive"
    archive.mkdir()
    for f in sorted((out / "runs").glob("*.mcap")):
        shutil.copy(f, archive / f.name)
    res, secs = {}, {}
    for where, args in (("local", ["--profile", "workflow/profiles/default"]),
                        # the shipped profile unchanged, but the first status check after 1 s, not 40
                        ("slurm", ["--profile", "workflow/profiles/slurm", "--slurm-init-seconds-before-status-checks",
                                   "1"])):
        cfg = write_config(tmp_path / f"{where}.yaml", campaign="re", results=str(tmp_path / where),
                           archive={"runs": [str(archive / "*.mcap")]})
        t0 = time.perf_counter()
        p = smk(*args, "--configfile", str(cfg), timeout=600)
        secs[where] = time.perf_counter() - t0
        res[where] = tmp_path / where / "re"
    log = p.stdout + p.stderr
    submitted = dict(re.findall(r"submitted with SLURM jobid (\d+) \(log: \S*/rule_(\w+)/", log))
    stats = jobs_of(log)
    analysis = {rule: n for rule, n in stats.items() if rule != "all"}          # `all` is a localrule
    assert analysis and sorted(submitted.values()) == sorted(r for r, n in analysis.items() for _ in range(n))
    q = subprocess.run(["sacct", "-n", "-X", "-P", "-j", ",".join(submitted), "-o", "JobID,State,Comment"],
                       capture_output=True, text=True, timeout=30, check=True)
    states = {line.split("|")[0]: line.split("|")[1:] for line in q.stdout.splitlines() if line}
    assert set(states) == set(submitted), q.stdout
    for jid, (state, comment) in states.items():
        assert state == "COMPLETED" and comment.startswith(f"rule_{submitted[jid]}"), (jid, state, comment)
    for name in ("endpoints.json", "comparison.csv", "endpoints.md", "summary.md",
                 *(f"poses/{f.stem}.csv" for f in archive.glob("*.mcap"))):
        assert (res["slurm"] / name).read_bytes() == (res["local"] / name).read_bytes(), name
    def timeless(d):                                           # fit.json says how long the fit took
        return {k: timeless(v) for k, v in d.items() if k != "seconds"} if isinstance(d, dict) else d
    local_fit, slurm_fit = (timeless(json.loads((res[w] / "fit.json").read_text())) for w in ("local", "slurm"))
    assert local_fit == slurm_fit
    print(f"reanalysis of {len(list(archive.glob('*.mcap')))} runs: local {secs['local']:.1f} s, "
          f"SLURM {secs['slurm']:.1f} s ({len(submitted)} SLURM jobs)")


@pytest.mark.slow
def test_a_campaign_on_the_sim_lab_rig(tmp_path):
    """rig: sim-lab end to end: the drives over slcan in their own process, the camera over
    MJPEG and OpenCV; the runs' metadata say so, and the claim is judged as on sim."""
    from lmee.runfile import RunReader

    cfg = write_config(tmp_path / "simlab.yaml", campaign="simlab", results=str(tmp_path / "results"), rig="sim-lab",
                       rig_set={"sim.speed": 50, "sim.seed": 3}, grasp_angles_deg=[2.4, 7.2], repetitions=1,
                       protocol_step_deg=2.0, frame_every_steps=2, identify={"bootstrap": 0},
                       sensitivity={"points": 3})
    smk("--profile", "workflow/profiles/default", "--configfile", str(cfg))
    out = tmp_path / "results" / "simlab"
    doc = json.loads((out / "endpoints.json").read_text())
    assert doc["provenance"]["rig"] == "sim-lab" and doc["provenance"]["simulated"] is True
    assert doc["claim"]["holds"] and abs(doc["claim"]["mean_abs_x_mm"] - 28.0) < 1.0
    md = RunReader(out / "runs" / "g2.4deg_r1.mcap").scan().metadata["rig"]
    assert md["can"]["interface"] == "slcan" and md["camera"]["backend"] == "opencv"
    assert (out / "accuracy.csv").exists() and "SIMULATED" in (out / "summary.md").read_text()
