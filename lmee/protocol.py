"""The manipulation protocol of the paper's §V as data.

A protocol is a tuple of :class:`Segment` (one operation of one cycle: joint increments
of both fingers); :func:`joint_path` cuts it into basic motions of at most ``step_deg``.

"Both fingers CCW by α" means θ_r += α, θ_l −= α (DESIGN.md §4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "RunSpec",
    "PAPER_GRASP_ANGLES_DEG",
    "Segment",
    "JointPath",
    "paper_protocol",
    "PAPER_GRASP_ANGLES_DEG",
    "PAPER_MAX_GRASP_DEG",
    "PAPER_END_POINT_MM",
    "PAPER_ROTATION_DEG",
    "is_paper_rotation",
    "run_rotation_deg",
    "mirrored",
    "joint_path",
    "nearest_motion",
]

#: The five grasp angles of Operation 1 used in the paper (2.4 to 7.2 deg, step 1.2).
PAPER_GRASP_ANGLES_DEG = (2.4, 3.6, 4.8, 6.0, 7.2)
#: The largest of them (the protocol's widest joint range: the preflight's default)
PAPER_MAX_GRASP_DEG = max(PAPER_GRASP_ANGLES_DEG)
#: Operation 2's rotation of both fingers in the paper (Operations 3-4 sweep twice it), deg
PAPER_ROTATION_DEG = 20.0
#: The manipulation end point the paper reports whatever the grasp force (Fig. 9), mm
PAPER_END_POINT_MM = 28.0


def is_paper_rotation(rotation_deg: float) -> bool:
    """Whether Operation 2 rotates as in the paper (:data:`PAPER_ROTATION_DEG`)."""
    return abs(float(rotation_deg) - PAPER_ROTATION_DEG) < 1e-9


def run_rotation_deg(run) -> float:
    """Operation 2's rotation of a run's ``run`` record (or an ``added_runs`` entry): the
    paper's where it does not say (every run recorded before designed rotations)."""
    r = run.get("rotation_deg")
    return PAPER_ROTATION_DEG if r is None else float(r)


@dataclass(frozen=True)
class RunSpec:
    """A run to record, as a campaign adds it and a design proposes it: its grasp angle and
    Operation 2's rotation (the paper's by default). :meth:`parse` is the one reader of the
    forms it is written in (a campaign's ``added_runs`` entry: a number or ``{grasp_angle_deg,
    rotation_deg}``; a design's candidate: a number or a (grasp angle, rotation) pair; a
    proposed run's dict); :attr:`label` the one way it is shown, :attr:`entry` the one way it
    is written into a campaign."""
    grasp_angle_deg: float
    rotation_deg: float = PAPER_ROTATION_DEG

    @classmethod
    def parse(cls, value) -> "RunSpec":
        if isinstance(value, RunSpec):
            return value
        if isinstance(value, dict):
            return cls(float(value["grasp_angle_deg"]), run_rotation_deg(value))
        if isinstance(value, (tuple, list)):
            return cls(float(value[0]), float(value[1]))
        return cls(float(value))

    @property
    def paper_rotation(self) -> bool:
        return is_paper_rotation(self.rotation_deg)

    @property
    def label(self) -> str:
        """For people: ``9.6 deg``, or ``4.8 deg (rotation 30 deg)``."""
        return f"{self.grasp_angle_deg:g} deg" + ("" if self.paper_rotation else f" (rotation {self.rotation_deg:g} deg)")

    @property
    def entry(self):
        """As a campaign's ``added_runs`` entry: the grasp angle, or with a rotation other than
        the paper's, ``{grasp_angle_deg, rotation_deg}``."""
        if self.paper_rotation:
            return self.grasp_angle_deg
        return {"grasp_angle_deg": self.grasp_angle_deg, "rotation_deg": self.rotation_deg}

    def run_id(self, repetition: int) -> str:
        """``g<angle>deg_r<n>``; with another rotation than the paper's 20 deg,
        ``g<angle>deg_rot<rotation>_r<n>``."""
        rot = "" if self.paper_rotation else f"_rot{float(self.rotation_deg):g}"
        return f"g{self.grasp_angle_deg:g}deg{rot}_r{repetition}"


@dataclass(frozen=True)
class Segment:
    """One operation: both joints move by the given increments, simultaneously.

    Attributes
    ----------
    op : operation number of §V (1, 2, 3, 4, 6, 7; Operation 5 is the repetition of 3–4).
    cycle : repetition index of Operations 3–4 (1, 2, 3); 1 for the others.
    dtheta_r_deg, dtheta_l_deg : joint increments [deg].
    """

    op: int
    cycle: int
    dtheta_r_deg: float
    dtheta_l_deg: float


@dataclass(frozen=True)
class JointPath:
    """Joint angles of each basic motion with its operation labels.

    All arrays have shape (n,). Angles in degrees; the start (θ_r = θ_l = 0) is not a row.
    """

    op: np.ndarray
    cycle: np.ndarray
    theta_r_deg: np.ndarray
    theta_l_deg: np.ndarray

    def __len__(self) -> int:
        return int(self.op.shape[0])


def paper_protocol(grasp_angle_deg: float, rotation_deg: float = PAPER_ROTATION_DEG, cycles: int = 3) -> tuple[Segment, ...]:
    """The 7-operation protocol of §V for one grasp angle.

    1. both fingers inward to the grasp angle g;  2. both CCW by 20 deg;
    3. both CW by 40 deg;  4. both CCW by 40 deg;  5. Operations 3–4 three times in all;
    6. both CW by 20 deg (back to the grasp of Operation 1);  7. back to the initial state.
    """
    g = float(grasp_angle_deg)
    r = float(rotation_deg)
    segs = [Segment(1, 1, g, g), Segment(2, 1, r, -r)]
    for c in range(1, cycles + 1):
        segs.append(Segment(3, c, -2 * r, 2 * r))
        segs.append(Segment(4, c, 2 * r, -2 * r))
    segs.append(Segment(6, 1, -r, r))
    segs.append(Segment(7, 1, -g, -g))
    return tuple(segs)


def mirrored(segments: tuple[Segment, ...]) -> tuple[Segment, ...]:
    """The protocol seen in a mirror through the y axis: the fingers swap roles."""
    return tuple(Segment(s.op, s.cycle, s.dtheta_l_deg, s.dtheta_r_deg) for s in segments)


def joint_path(segments: tuple[Segment, ...], step_deg: float = 0.1) -> JointPath:
    """Cut a protocol into basic motions of at most ``step_deg`` per joint.

    Each segment is split into equal increments so that it ends exactly on its target;
    joint angles are accumulated from segment end points, never by summing steps.
    """
    if not (step_deg > 0 and math.isfinite(step_deg)):
        raise ValueError(f"step_deg must be a positive number, got {step_deg!r}")
    ops, cycles, qr, ql = [], [], [], []
    done_r: list[float] = []
    done_l: list[float] = []
    for s in segments:
        # Correctly rounded start of this segment, so a protocol that returns to the
        # start ends on exactly 0.0.
        r0, l0 = math.fsum(done_r), math.fsum(done_l)
        span = max(abs(s.dtheta_r_deg), abs(s.dtheta_l_deg))
        n = max(1, math.ceil(span / step_deg - 1e-9))
        k = np.arange(1, n + 1) / n
        qr.append(r0 + s.dtheta_r_deg * k)
        ql.append(l0 + s.dtheta_l_deg * k)
        ops.append(np.full(n, s.op, dtype=np.int16))
        cycles.append(np.full(n, s.cycle, dtype=np.int16))
        done_r.append(s.dtheta_r_deg)
        done_l.append(s.dtheta_l_deg)
    return JointPath(np.concatenate(ops), np.concatenate(cycles), np.concatenate(qr), np.concatenate(ql))


def nearest_motion(frame_joints: np.ndarray, motion_joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each (θ_r, θ_l) row of ``frame_joints``, the index of the nearest row of
    ``motion_joints`` and its distance in degrees."""
    d2 = ((frame_joints[:, None, :] - motion_joints[None, :, :]) ** 2).sum(axis=2)
    idx = np.argmin(d2, axis=1)
    return idx, np.sqrt(d2[np.arange(len(idx)), idx])
