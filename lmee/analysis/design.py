"""The next runs to record: sequential optimal design on the hand's fit.

Given a fit (``fit.json`` of :func:`lmee.analysis.identify.identify`), the information of the
runs so far is M₀ = Σ⁻¹, Σ the fit's Jacobian covariance (the camera noise, scaled by the
fit's own χ²/ν as the fit's intervals are). A candidate run ξ (a grasp angle of the paper's
protocol) adds M_ξ = J_ξᵀ J_ξ / s², J_ξ the LMEE sensitivities of its frames' x, y, θ to the
fitted parameters at the estimate (central differences), divided by the stated noise. The
design chooses the N distinct candidates that maximise log det(M₀ + Σ M_ξ) (D) or minimise
tr (M₀ + Σ M_ξ)⁻¹ (A): an exhaustive search over the candidate subsets while they are few
(:data:`EXHAUSTIVE_LIMIT`), a greedy one beyond.

A parameter the fit reports *not determined* because the runs disagree more than the camera
allows (the between-runs spread τ of its random-effects interval) is not helped by the
camera's information: more runs of this kind shrink its (random-effects) interval only as
1/√runs, and the design says how many runs that would take, or that no run of this kind
determines it.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from lmee.analysis.identify import Z95, re_shrink, runs_for
from lmee.protocol import PAPER_ROTATION_DEG, RunSpec

__all__ = ["EXHAUSTIVE_LIMIT", "candidate_information", "criterion", "choose_runs", "Design", "design_runs",
           "fit_information", "feasible", "parse_candidates", "as_added_run"]

#: the largest number of candidate subsets searched exhaustively
EXHAUSTIVE_LIMIT = 20000


def parse_candidates(spec: str) -> list[tuple[float, float]]:
    """``grasp_angle_deg=LOW:HIGH:STEP[ rotation_deg=LOW:HIGH:STEP]`` → the (grasp angle,
    rotation) grid; the rotation the paper's 20 deg when not given. ValueError naming the part."""
    ranges = {}
    for part in spec.split():
        key, _, rng = part.partition("=")
        try:
            lo, hi, step = (float(v) for v in rng.split(":"))
        except ValueError:
            lo = hi = step = None
        if (lo is None or key not in ("grasp_angle_deg", "rotation_deg") or key in ranges
                or not (step > 0 and hi >= lo > 0)):
            raise ValueError(f"--candidates {spec!r}: expected grasp_angle_deg=LOW:HIGH:STEP, optionally with "
                             f"rotation_deg=LOW:HIGH:STEP (part {part!r})")
        ranges[key] = [round(float(v), 6) for v in np.arange(lo, hi + step / 2, step)]
    if "grasp_angle_deg" not in ranges:
        raise ValueError(f"--candidates {spec!r}: expected grasp_angle_deg=LOW:HIGH:STEP")
    return [(g, r) for g in ranges["grasp_angle_deg"] for r in ranges.get("rotation_deg", [PAPER_ROTATION_DEG])]


def as_added_run(proposed: dict):
    """A proposed run as a campaign's ``added_runs`` entry (:attr:`lmee.protocol.RunSpec.entry`)."""
    return RunSpec.parse(proposed).entry


def fit_information(fit: dict) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(keys, estimate, M₀) from a fit document's ``fit`` part: M₀ the inverse of the
    covariance its Jacobian intervals and correlations make."""
    keys = list(fit["keys"])
    est = np.array([fit["estimate"][k] for k in keys], float)
    sd = np.array([(fit["ci_jacobian"][k][1] - fit["ci_jacobian"][k][0]) / (2 * Z95) for k in keys])
    corr = np.array(fit["correlation"], float)
    cov = corr * np.outer(sd, sd)
    return keys, est, np.linalg.inv(cov)


def candidate_information(params, keys: list[str], grasp_angle_deg: float, step_deg: float, frame_every: int,
                          s_xy_mm: float, s_theta_deg: float, s2: float = 1.0, rel_step: float = 1e-4,
                          rotation_deg: float = PAPER_ROTATION_DEG) -> np.ndarray:
    """M_ξ of one run at ``grasp_angle_deg`` (Operation 2 rotating by ``rotation_deg``): JᵀJ / s²,
    J the derivative of every frame's (x / s_xy, y / s_xy, θ / s_θ) with respect to ``keys`` at
    ``params`` (central differences). A frame whose contact changes within the difference step
    (the fingertips just touching as the grasp opens at the end of Operation 7) has no
    derivative there: it adds no information (its difference quotient grows as 1/step — found
    by checking J against finite differences of :func:`lmee.simulate`)."""
    from lmee.model.params import with_overrides
    from lmee.model.solvers import solve_path
    from lmee.model.simulation import protocol_path

    _, qr, ql = protocol_path(float(grasp_angle_deg), float(step_deg), float(rotation_deg))
    frames = np.arange(frame_every - 1, len(qr), frame_every)
    scale = np.array([s_xy_mm, s_xy_mm, s_theta_deg])

    def seen(p):
        res = solve_path(p, qr, ql, "exact")
        x0, y0, _ = res.start
        return ((np.c_[res.x - x0, res.y - y0, np.degrees(res.theta_obj)][frames] / scale).ravel(),
                np.repeat(res.contact[frames], 3))

    base = {k: _get(params, k) for k in keys}
    _, held = seen(params)
    cols = []
    for k in keys:
        h = rel_step * max(abs(base[k]), 1.0)
        up, held_up = seen(with_overrides(params, {**base, k: base[k] + h}))
        down, held_down = seen(with_overrides(params, {**base, k: base[k] - h}))
        cols.append(np.where((held == held_up) & (held == held_down), (up - down) / (2 * h), 0.0))
    J = np.column_stack(cols)
    J = np.where(np.isfinite(J), J, 0.0)
    return J.T @ J / s2


def feasible(params, grasp_angle_deg: float, step_deg: float, rotation_deg: float = PAPER_ROTATION_DEG,
             joint_limits_deg: tuple[float, float] | None = None) -> bool:
    """Whether the protocol at this grasp angle and rotation is one the hand can do: within its
    reach (:func:`lmee.model.simulation.max_grasp_angle_deg`), its joints within
    ``joint_limits_deg`` (g − rotation .. g + rotation), and both fingertips in contact at every
    basic motion of the manipulation (Operations 2–6; the object may be free before the grasp
    closes in Operation 1 and after it opens in Operation 7)."""
    from lmee.model.simulation import max_grasp_angle_deg, protocol_path, simulate_path

    if not (0 < grasp_angle_deg < max_grasp_angle_deg(params)):
        return False
    if joint_limits_deg is not None and not (joint_limits_deg[0] <= grasp_angle_deg - rotation_deg
                                             and grasp_angle_deg + rotation_deg <= joint_limits_deg[1]):
        return False
    try:
        path, _, _ = protocol_path(float(grasp_angle_deg), float(step_deg), float(rotation_deg))
        t = simulate_path(path, params)[0]
        return bool(t["contact"][t["op"].between(2, 6)].all())
    except ValueError:                     # an input the model refuses (InputError too) is not a run to propose
        return False


def _get(params, key: str) -> float:
    section, name = key.split(".", 1)
    return float(getattr(getattr(params, section), name))


def criterion(M: np.ndarray, kind: str = "D") -> float:
    """The design's score of an information matrix, larger is better: log det M (D) or
    −tr M⁻¹ (A); −inf for a singular M."""
    sign, logdet = np.linalg.slogdet(M)
    if sign <= 0:
        return -math.inf
    return float(logdet) if kind == "D" else -float(np.trace(np.linalg.inv(M)))


def choose_runs(M0: np.ndarray, candidates: list[np.ndarray], n: int, kind: str = "D") -> tuple[list[int], str]:
    """The ``n`` distinct candidates (indices) whose information added to M₀ scores best, and
    how they were found ('exhaustive' or 'greedy')."""
    n = min(n, len(candidates))
    if math.comb(len(candidates), n) <= EXHAUSTIVE_LIMIT:
        best, pick = -math.inf, []
        for combo in itertools.combinations(range(len(candidates)), n):
            score = criterion(M0 + sum(candidates[i] for i in combo), kind)
            if score > best:
                best, pick = score, list(combo)
        ordered, M = [], M0.copy()               # the chosen set, the most informative first
        while pick:
            i = max(pick, key=lambda j: criterion(M + candidates[j], kind))
            ordered.append(i)
            pick.remove(i)
            M = M + candidates[i]
        return ordered, "exhaustive"
    pick: list[int] = []
    M = M0.copy()
    for _ in range(n):
        scores = [criterion(M + c, kind) if i not in pick else -math.inf for i, c in enumerate(candidates)]
        i = int(np.argmax(scores))
        pick.append(i)
        M = M + candidates[i]
    return pick, "greedy"


@dataclass
class Design:
    keys: list
    estimate: dict
    criterion: str
    search: str
    proposed: list                       # [{grasp_angle_deg, half_width_after: {key: ±}}], in the order chosen
    half_width_now: dict                 # key -> the Jacobian 95 % half-width of the runs so far
    model_error: dict = field(default_factory=dict)   # key -> what more runs of this kind do to it
    candidates: list = field(default_factory=list)   # [grasp angle, rotation] considered (within reach, limits)
    model_error_after: dict = field(default_factory=dict)   # key -> its reported half-width after these runs

    def as_dict(self) -> dict:
        from dataclasses import asdict
        return asdict(self)

    def lines(self) -> list[str]:
        out = [f"design ({self.criterion}-optimal, {self.search} search) on the fitted hand "
               + ", ".join(f"{k} = {v:.4g}" for k, v in self.estimate.items()),
               "now (camera noise):   " + ", ".join(f"{k} ±{v:.3g}" for k, v in self.half_width_now.items())]
        for i, p in enumerate(self.proposed, 1):
            out.append(f"run {i}: grasp angle {RunSpec.parse(p).label} -> "
                       + ", ".join(f"{k} ±{v:.3g}" for k, v in p["half_width_after"].items()))
        out += [f"{k}: {why}" for k, why in self.model_error.items()]
        return out


def design_runs(fit_doc: dict, params, angles, n: int = 3, kind: str = "D", step_deg: float = 0.1,
                frame_every: int = 2, determined_within: float = 0.1,
                joint_limits_deg: tuple[float, float] | None = None) -> Design:
    """Propose ``n`` runs among the candidates ``angles`` (grasp angles, or (grasp angle,
    Operation 2's rotation) pairs) for the fit in ``fit_doc`` (a ``fit.json``), with ``params``
    the hand the fit started from (the estimate is set in it); a candidate whose joints leave
    ``joint_limits_deg`` is not one."""
    from lmee.model.params import with_overrides

    if kind not in ("D", "A"):
        raise ValueError(f"criterion {kind!r}: D or A")
    fit = fit_doc["fit"]
    keys, est, M0 = fit_information(fit)
    good = fit.get("goodness") or {}
    s2 = max(float(good.get("reduced", 1.0)), 1.0)
    s_xy, s_th = float(good.get("noise_mm", 0.1)), float(good.get("noise_deg", 0.2))
    p = with_overrides(params, dict(zip(keys, map(float, est))))
    given = [(r.grasp_angle_deg, r.rotation_deg) for r in map(RunSpec.parse, angles)]
    usable = [(g, r) for g, r in given if feasible(p, g, step_deg, r, joint_limits_deg)]
    if not usable:
        raise ValueError(f"no candidate run ({', '.join(RunSpec(g, r).label for g, r in given)}) is within the fitted hand's "
                         "reach" + (f" and the joint limits {joint_limits_deg[0]:g}..{joint_limits_deg[1]:g} deg"
                                    if joint_limits_deg else "") + " and in contact at every motion ("
                         + ", ".join(f"{k} = {v:.4g}" for k, v in zip(keys, est)) + ")")
    cands = [candidate_information(p, keys, g, step_deg, frame_every, s_xy, s_th, s2, rotation_deg=r)
             for g, r in usable]
    pick, search = choose_runs(M0, cands, n, kind)

    def half(M):
        return {k: float(Z95 * math.sqrt(max(v, 0.0))) for k, v in zip(keys, np.diag(np.linalg.inv(M)))}

    proposed, M = [], M0.copy()
    for i in pick:
        M = M + cands[i]
        proposed.append({"grasp_angle_deg": usable[i][0], "rotation_deg": usable[i][1], "half_width_after": half(M)})
    model_error, model_error_after = {}, {}
    for k in keys:
        br = (fit.get("between_runs") or {}).get(k) or {}
        if k in (fit.get("not_determined") or {}) and br.get("tau") and br.get("k"):
            runs_now = int(br["k"])
            now = 0.5 * (fit["ci"][k][1] - fit["ci"][k][0])          # the reported (random-effects) interval
            target = determined_within * abs(fit["estimate"][k])
            after = now * re_shrink(runs_now, len(pick))      # the one prediction (identify's interval)
            need = runs_for(now, runs_now, target)
            model_error_after[k] = float(after)
            model_error[k] = (f"not determined by the camera but by the model error (the runs disagree by τ = "
                              f"{br['tau']:.3g} between them, its interval ±{now:.3g} from {runs_now} runs); runs of "
                              f"this kind shrink that only as t/√runs: ±{after:.3g} after these {len(pick)} more, "
                              f"±{target:.3g} (±{100 * determined_within:g} %, 'determined') after "
                              + (f"about {need} runs" if math.isfinite(need) else "more than 10 000 runs")
                              + (" — no run of this kind will determine it" if need > 100 else ""))
    return Design(keys, dict(zip(keys, map(float, est))), kind, search, proposed, half(M0), model_error,
                  [list(c) for c in usable], model_error_after)
