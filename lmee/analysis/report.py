"""The campaign's documents: ``endpoints.json`` / ``endpoints.md`` (the claim's verdict and
every operation end) and ``summary.md`` (what produced the data, the verdict, the hand
identified from the runs and whether the claim survives its uncertainty). Pure: tables and
dicts in, a dict or text out; the workflow's scripts write them."""

from __future__ import annotations

import json

import pandas as pd

from lmee.analysis.claims import claims_table_markdown
from lmee.analysis.endpoints import ClaimVerdict
from lmee.provenance import SIMULATED_RIG, provenance_line

__all__ = ["claim_statement", "endpoints_document", "endpoints_markdown", "summary_markdown"]


def claim_statement(end_point_mm: float) -> str:
    return (f"the manipulation end points agree at about ±{end_point_mm:g} mm whatever the grasp force "
            "(Inoue & Hirai, Fig. 9)")


def endpoints_document(ends: pd.DataFrame, verdict: ClaimVerdict, provenance: dict) -> dict:
    """``endpoints.json``: the provenance, the claim with its verdict, every operation end."""
    return {
        "provenance": dict(provenance),
        "data": provenance_line(provenance),
        "claim": {"statement": claim_statement(verdict.end_point_mm), **verdict.as_dict()},
        "ends": json.loads(ends.to_json(orient="records")),
    }


def endpoints_markdown(ends: pd.DataFrame, verdict: ClaimVerdict, provenance: dict, floor_mm: float,
                       k_sigma: float) -> str:
    """``endpoints.md``: the verdict, its numbers, and a table of every operation end."""
    v = verdict
    lines = [f"# End points and the ±{v.end_point_mm:g} mm claim", "", f"_{provenance_line(provenance)}_", "",
             f"**Verdict: the claim {'holds' if v.holds else 'does not hold'}** — {v.reason}.", "",
             f"- mean |x| of the manipulation end points: {v.mean_abs_x_mm:.2f} mm (paper: {v.end_point_mm:g} mm)",
             f"- largest spread of one end point across grasp angles: {v.spread_mm:.2f} mm",
             f"- repeatability (pooled SD over the three cycles): {v.repeatability_mm:.3f} mm",
             f"- tolerance used: {v.tolerance_mm:.2f} mm = max({floor_mm:g} mm, {k_sigma:g} × repeatability)",
             f"- {v.n_runs} runs, {v.n_angles} grasp angles", "",
             "| run | grasp deg | op | cycle | x exp | x sim | y exp | y sim | θ exp | θ sim |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for row in ends.itertuples():
        lines.append(f"| {row.run} | {row.grasp_angle_deg:g} | {row.op} | {row.cycle} | {row.exp_x_mm:.2f} | "
                     f"{row.sim_x_mm:.2f} | {row.exp_y_mm:.2f} | {row.sim_y_mm:.2f} | {row.exp_theta_obj_deg:.2f} | "
                     f"{row.sim_theta_obj_deg:.2f} |")
    return "\n".join(lines) + "\n"


def summary_markdown(endpoints: dict, fit_doc: dict, survival, config: dict, provenance: dict,
                     suspensions: dict | None = None, claims: list[dict] | None = None) -> str:
    """``summary.md`` from ``endpoints.json``, ``fit.json``, the claim's survival
    (:func:`lmee.analysis.identify.claim_survival`), the validated campaign config, each
    run's suspensions (run → [{t_s, step, seconds, reason}]) and ``claims.json``'s claims
    (a table of the paper's claims and their verdicts after the campaign's lines)."""
    c = endpoints["claim"]
    lines = ["# LMEE campaign summary", "", provenance_line(provenance), ""]
    if provenance.get("simulated"):
        lines += [f"**The data come from the {SIMULATED_RIG}**", ""]
    lines += [f"- campaign: {config['campaign']}; rig: {provenance['rig']}; grasp angles: {config['grasp_angles_deg']}; "
              f"repetitions: {config['repetitions']}; step {config['protocol_step_deg']} deg; a frame every "
              f"{config['frame_every_steps']} steps",
              f"- config hash: {provenance['config_hash']}; lmee {provenance['lmee_version']}",
              f"- verdict on the ±{c['end_point_mm']:g} mm claim: **{'holds' if c['holds'] else 'does not hold'}** "
              f"— {c['reason']}"]
    f = fit_doc["fit"]
    g = f.get("goodness") or {}
    if g:                                  # beside the verdict: whether the fitted model explains the runs
        lines.append(f"- the hand's fit: {'' if g['fits'] else '**'}{g['line']}{'' if g['fits'] else '**'}")
    if claims:
        lines += ["", "## The paper's claims, judged from these data", "", claims_table_markdown(claims).rstrip()]
    undetermined = f.get("not_determined", {})
    lines += ["", "## The hand identified from the runs", "",
              "The 95 % interval includes the model error: each run is also fitted alone, and where the runs "
              "disagree more than the camera noise allows, the interval is their spread (random effects). "
              "The Jacobian interval beside it is the camera noise alone.", "",
              "| parameter | configured | fitted | 95 % interval | Jacobian only | bootstrap over runs |",
              "|---|---|---|---|---|---|"]
    for k, v in f["estimate"].items():
        ci, cj, cb = f["ci"][k], f["ci_jacobian"][k], (f["ci_bootstrap"] or {}).get(k)
        shown = "**not determined**" if k in undetermined else f"{ci[0]:.3f} .. {ci[1]:.3f}"
        lines.append(f"| {k} | {fit_doc['configured'][k]:g} ({fit_doc['provenance_of_configured'][k]}) | {v:.3f} | "
                     f"{shown} | {cj[0]:.3f} .. {cj[1]:.3f} | " + (f"{cb[0]:.3f} .. {cb[1]:.3f}" if cb else "—") + " |")
    lines += ["", "| run | RMS residual x, y (mm), θ (deg) | fitted alone |", "|---|---|---|"]
    for run, r in f["residual_rms"].items():
        alone = ", ".join(f"{k.split('.')[-1]} {v:.3f}" for k, v in f["per_run"].get(run, {}).items())
        lines.append(f"| {run} | {r['x_mm']:.3f}, {r['y_mm']:.3f}, {r['theta_obj_deg']:.2f} | {alone} |")
    lines.append("")
    for flag in f["not_separable"]:
        lines.append(f"- {flag}")
    for run, why in f["excluded"].items():
        lines.append(f"- excluded: {why}")
    s = survival
    lines += ["", f"With the fitted hand the LMEE end point is {s.end_point_mm:.2f} ± {s.delta_mm:.2f} mm (the "
              "parameters' 95 % intervals through the sensitivities and the fit's correlations; a parameter not "
              "determined with its whole search range); "
              f"the claim **{'survives' if s.survives else 'does not survive'}** "
              f"the parameter uncertainty at the tolerance of {s.tolerance_mm:.2f} mm."]
    held = {r: v for r, v in (suspensions or {}).items() if v}
    lines += ["", "## Suspensions", ""]
    if not held:
        lines.append("No run was suspended (the hand never had to hold for the lab).")
    else:
        lines += ["| run | at (s from its start) | basic motion | held (s) | why |", "|---|---|---|---|---|"]
        for run, events in held.items():
            for e in events:
                secs = "not resumed" if e.get("seconds") is None else f"{e['seconds']:.1f}"
                lines.append(f"| {run} | {e['t_s']:.1f} | {e.get('step')} | {secs} | {e.get('reason', '')} |")
    return "\n".join(lines) + "\n"
