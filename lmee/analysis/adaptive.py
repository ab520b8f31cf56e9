"""One step of an adaptive campaign: is the hand known well enough, and if not,
which runs next — pure functions; the queue's worker (:mod:`lmee.lab.worker`) does the
recording, the identification and the design around them.

A step ends one of six ways, checked in this order (``design``, between them, asks for a design
and is decided again with it):

- ``target``: every target parameter's reported 95 % half-width (``fit.json``'s ``ci``: the
  between-runs spread included) is within its target and the fit determines it. With fewer
  than three runs the interval is the camera's alone (the model error cannot be measured) and
  no target counts as met.
- ``budget``: the campaign has recorded ``max_runs`` runs.
- ``diverging``: the last step's runs widened every unmet target's interval (both intervals
  from three or more runs) where its design predicted they would shrink it: the runs disagree
  more as they are added — the model error grows with the runs the design chooses, and more
  of them will not determine the hand.
- ``no-gain``: the best proposal would shrink no unmet target's half-width by ``min_gain`` or
  more (a parameter the model error decides shrinks only as t/√runs: :func:`re_shrink`).
- ``out-of-reach``: spending the rest of the budget on runs like the best proposal would still
  leave a target unmet (the half-width extrapolated as 1/√information: each step adding what
  the proposal adds).
- ``next``: the proposed runs are queued as the next step.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

from lmee.analysis.identify import re_shrink
from lmee.protocol import RunSpec

__all__ = ["MIN_RUNS_FOR_TARGET", "achieved_half_widths", "predicted_half_widths", "Step", "decide", "next_config",
           "history_entry", "runs_left", "is_finite_fit", "run_label", "reachable", "reachable_half_width"]

#: fewer runs than this give an interval without the model error: no target is met on it
MIN_RUNS_FOR_TARGET = 3


def achieved_half_widths(fit: dict) -> dict:
    """key -> the reported 95 % half-width (``fit["ci"]``) of a fit document's ``fit`` part."""
    return {k: 0.5 * (float(fit["ci"][k][1]) - float(fit["ci"][k][0])) for k in fit["keys"]}


def _parts(key: str, achieved: float, design: dict, fit: dict | None):
    """(camera half-width now, after the proposal, the runs k of a random-effects interval or None)."""
    last = design["proposed"][-1]["half_width_after"] if design["proposed"] else design["half_width_now"]
    now, after = float(design["half_width_now"][key]), float(last[key])
    br = ((fit or {}).get("between_runs") or {}).get(key) or {}
    k = int(br["k"]) if br.get("k", 0) >= 2 else None
    if k is None and now > 0:           # the achieved interval is the camera's: scale it as the design does
        now, after = achieved, achieved * after / now
    return now, after, k


def predicted_half_widths(achieved: dict, design: dict, fit: dict | None = None) -> dict:
    """key -> the half-width expected after the design's proposed runs.

    The reported interval is the larger of the camera's (the Jacobian's: it shrinks as the
    design's information predicts) and, from three runs, the random-effects one of the runs'
    spread, which ``n`` more runs shrink as t₀.₉₇₅(k+n−1)/t₀.₉₇₅(k−1)·√(k/(k+n)) whatever
    the camera (its t quantile and, where a model error τ was measured, its spread). A
    parameter the fit calls not determined: the design's ``model_error_after``."""
    n = len(design["proposed"])
    out = {}
    for key, a in achieved.items():
        if key in (design.get("model_error_after") or {}):
            out[key] = float(design["model_error_after"][key])
            continue
        _, after, k = _parts(key, a, design, fit)
        out[key] = max(after, a * re_shrink(k, n)) if k else after
    return out


def reachable_half_width(key: str, achieved: float, design: dict, fit: dict | None, steps: int) -> float:
    """The half-width after ``steps`` more steps like the design's proposal: the camera's
    extrapolated as 1/√information (each step adding what the proposal adds), the runs'
    spread as :func:`predicted_half_widths` says, the larger."""
    now, after, k = _parts(key, achieved, design, fit)
    cam = reachable(now, after, steps)
    return max(cam, achieved * re_shrink(k, steps * len(design["proposed"]))) if k else cam


@dataclass
class Step:
    decision: str                 # target | budget | diverging | design | no-gain | out-of-reach | next
    reason: str
    runs: int
    achieved: dict
    unmet: list
    proposed: list = field(default_factory=list)          # the next runs, as added_runs entries (decision next)
    predicted: dict = field(default_factory=dict)         # key -> half-width after them
    gain: float | None = None

    def as_dict(self) -> dict:
        return {"decision": self.decision, "reason": self.reason, "runs": self.runs, "achieved": self.achieved,
                "unmet": self.unmet, "proposed": self.proposed, "predicted": self.predicted, "gain": self.gain}


def _unmet(fit: dict, achieved: dict, targets: dict, runs: int) -> list:
    nd = fit.get("not_determined") or {}
    if runs < MIN_RUNS_FOR_TARGET:
        return list(targets)
    return [k for k, t in targets.items() if k in nd or achieved[k] > t]


def decide(fit_doc: dict, spec: dict, runs: int, design: dict | None = None) -> Step:
    """The step after a campaign of ``runs`` runs with this fit document and adaptive ``spec``
    (the campaign's ``adaptive`` section, defaults filled). Without ``design`` the step is
    decided as far as it can be without one: ``target``, ``budget`` or ``design`` (a design is
    needed; call again with it, ``lmee design --json``'s document)."""
    fit = fit_doc["fit"]
    targets = spec["targets"]
    ach = achieved_half_widths(fit)
    unmet = _unmet(fit, ach, targets, runs)
    shown = ", ".join(f"{k} ±{ach[k]:.3g} (target ±{t:g})" for k, t in targets.items())
    if not unmet:
        return Step("target", f"every target met after {runs} runs: {shown}", runs, ach, [])
    if runs >= spec["max_runs"]:
        return Step("budget", f"the run budget is spent ({runs} of {spec['max_runs']} runs): {shown}", runs, ach,
                    unmet)
    last = (spec.get("history") or [None])[-1]
    if last and last.get("predicted") and last["runs"] >= MIN_RUNS_FOR_TARGET and all(
            ach[k] > last["achieved"][k] and last["predicted"][k] < last["achieved"][k] for k in unmet):
        return Step("diverging", "the last runs widened the interval where the design predicted they would shrink "
                    "it (" + ", ".join(f"{k} ±{last['achieved'][k]:.3g} -> ±{ach[k]:.3g}, predicted "
                                        f"±{last['predicted'][k]:.3g}" for k in unmet)
                    + "): the runs disagree more as they are added, the model error grows with the runs chosen; no "
                    f"run of this kind will determine it: {shown}", runs, ach, unmet)
    if design is None:
        return Step("design", f"{len(unmet)} target(s) not met after {runs} runs: {shown}", runs, ach, unmet)
    pred = predicted_half_widths(ach, design, fit)
    gains = {k: 1.0 - pred[k] / ach[k] for k in unmet if ach[k] > 0}
    gain = max(gains.values(), default=0.0)
    from lmee.analysis.design import as_added_run

    angles = [as_added_run(p) for p in design["proposed"]]
    if not angles or gain < spec["min_gain"]:
        limited = [k for k in unmet if k in (design.get("model_error") or {})]
        why = (f"the best proposal ({', '.join(map(run_label, angles)) or 'none'}) would shrink the unmet "
               f"targets by at most {100 * gain:.1f} % (less than {100 * spec['min_gain']:g} %)")
        if limited:
            why += f"; the model error, not the camera, decides {', '.join(limited)}: no run of this kind determines it"
        return Step("no-gain", why + f": {shown}", runs, ach, unmet, angles, pred, gain)
    per = len(angles)
    steps_left = (spec["max_runs"] - runs) // per
    reach = {k: reachable_half_width(k, ach[k], design, fit, steps_left) for k in unmet}
    short = [k for k in unmet if reach[k] > targets[k]]
    if short:
        return Step("out-of-reach", f"the rest of the budget ({steps_left * per} runs like the best proposal, "
                    f"{', '.join(map(run_label, angles))}) would still leave "
                    + ", ".join(f"{k} at ±{reach[k]:.3g} (target ±{targets[k]:g})" for k in short)
                    + f": {shown}", runs, ach, unmet, angles, pred, gain)
    return Step("next", f"{len(unmet)} target(s) not met after {runs} runs ({shown}); next: "
                f"{', '.join(map(run_label, angles))}, predicted "
                + ", ".join(f"{k} ±{pred[k]:.3g}" for k in targets), runs, ach, unmet, angles, pred, gain)


def reachable(achieved: float, predicted: float, steps: int) -> float:
    """The half-width after ``steps`` more steps that each add the information one step adds
    when it shrinks ``achieved`` to ``predicted``: ``achieved / √(1 + steps·(a²/p² − 1))``."""
    if steps <= 0 or predicted >= achieved:
        return float(achieved)
    return float(achieved / math.sqrt(1.0 + steps * ((achieved / predicted) ** 2 - 1.0)))


def run_label(entry) -> str:
    """An ``added_runs`` entry for people (:attr:`lmee.protocol.RunSpec.label`)."""
    return RunSpec.parse(entry).label


def next_config(config: dict, step: Step, estimate: dict) -> dict:
    """The campaign of the next step: the same campaign (its recorded runs are not recorded
    again) with the proposed runs added and this step in the adaptive history."""
    out = copy.deepcopy(config)
    out["added_runs"] = list(out.get("added_runs") or []) + list(step.proposed)
    ad = out["adaptive"]
    ad["history"] = list(ad.get("history") or []) + [history_entry(step, estimate)]
    return out


def history_entry(step: Step, estimate: dict) -> dict:
    """What the report's adaptive plot needs of a step: runs, estimate, achieved, and what the
    proposal predicted at how many runs."""
    return {"runs": step.runs, "estimate": dict(estimate), "achieved": dict(step.achieved),
            "proposed": list(step.proposed), "predicted": dict(step.predicted),
            "predicted_runs": step.runs + len(step.proposed), "decision": step.decision}


def runs_left(spec: dict, runs: int) -> int:
    """How many runs the next step may add."""
    return max(0, min(int(spec.get("batch", 1)), int(spec["max_runs"]) - runs))


def is_finite_fit(fit_doc: dict) -> bool:
    """Whether a fit document has finite intervals for every fitted key (a step needs them)."""
    fit = fit_doc.get("fit") or {}
    try:
        return all(math.isfinite(float(v)) for k in fit["keys"] for v in fit["ci"][k])
    except (KeyError, TypeError, ValueError):
        return False
