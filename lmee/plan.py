"""The protocol as a plan: the steps a rig runner executes, knowing nothing of the rig.

A plan is a tuple of steps built from :mod:`lmee.protocol`:

* :class:`Boundary` — an operation starts or ends (``op_start`` / ``op_end``, op, cycle);
* :class:`Move` — one basic motion: both joints to (θ_r, θ_l) [deg], its index in the path;
* :class:`Look` — take a camera frame (at the start, every ``frame_every_steps`` moves, and
  at every operation's end, so every end point is seen);
* :class:`Home` — home the drives (:func:`homing_plan`, what ``lmee rig home`` runs).

The runner (:mod:`hardware.runner`) executes it; the plan itself has no side effects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from lmee.protocol import PAPER_ROTATION_DEG, joint_path, paper_protocol

__all__ = ["Boundary", "Move", "Look", "Home", "Plan", "protocol_plan", "homing_plan"]


@dataclass(frozen=True)
class Boundary:
    kind: str          # "op_start" or "op_end"
    op: int
    cycle: int


@dataclass(frozen=True)
class Move:
    index: int         # basic motion index in the protocol, from 0
    op: int
    cycle: int
    theta_r_deg: float
    theta_l_deg: float


@dataclass(frozen=True)
class Look:
    why: str           # "start", "every", "op_end"


@dataclass(frozen=True)
class Home:
    """Home both drives (CiA 402 homing mode, ``hand.homing``: to a switch or here)."""
    method: int


@dataclass(frozen=True)
class Plan:
    grasp_angle_deg: float | None
    step_deg: float | None
    frame_every_steps: int
    steps: tuple
    kind: str = "protocol"         # "protocol" (the paper's; the drives must be homed) or "homing"
    rotation_deg: float | None = None   # Operation 2's rotation (a protocol plan's; the paper's 20)

    @property
    def description(self) -> str:
        if self.kind == "homing":
            return f"homing (method {self.steps[0].method})"
        return f"grasp angle {self.grasp_angle_deg:g} deg, {self.moves} basic motions"

    @property
    def moves(self) -> int:
        """Number of basic motions."""
        return sum(isinstance(s, Move) for s in self.steps)

    @property
    def looks(self) -> int:
        """Number of camera frames the plan takes."""
        return sum(isinstance(s, Look) for s in self.steps)


def protocol_plan(grasp_angle_deg: float, step_deg: float = 0.1, frame_every_steps: int = 1,
                  rotation_deg: float = PAPER_ROTATION_DEG) -> Plan:
    """The paper's 7-operation protocol for one grasp angle as a :class:`Plan` (Operation 2's
    rotation ``rotation_deg``: the paper's 20 deg unless an adaptive design chose another)."""
    if not (isinstance(frame_every_steps, int) and frame_every_steps >= 1):
        raise ValueError(f"frame_every_steps must be a positive integer, got {frame_every_steps!r}")
    if not (math.isfinite(rotation_deg) and rotation_deg > 0):
        raise ValueError(f"rotation_deg must be a positive number, got {rotation_deg!r}")
    path = joint_path(paper_protocol(grasp_angle_deg, rotation_deg), step_deg)
    n = len(path)
    steps: list = [Look("start")]                   # the start: the graphs' origin
    current = None
    for i in range(n):
        op, cyc = int(path.op[i]), int(path.cycle[i])
        if (op, cyc) != current:
            if current is not None:
                steps.append(Boundary("op_end", *current))
            steps.append(Boundary("op_start", op, cyc))
            current = (op, cyc)
        steps.append(Move(i, op, cyc, float(path.theta_r_deg[i]), float(path.theta_l_deg[i])))
        last_of_op = i == n - 1 or (int(path.op[i + 1]), int(path.cycle[i + 1])) != (op, cyc)
        if last_of_op:
            steps.append(Look("op_end"))
        elif (i + 1) % frame_every_steps == 0:
            steps.append(Look("every"))
    if current is not None:
        steps.append(Boundary("op_end", *current))
    return Plan(float(grasp_angle_deg), float(step_deg), frame_every_steps, tuple(steps),
                rotation_deg=float(rotation_deg))


def homing_plan(method: int) -> Plan:
    """Homing as a plan: one :class:`Home` step, run by the runner like any motion (its checks
    and stop request apply, the hand ends disabled on any fault, the run is recorded)."""
    return Plan(None, None, 1, (Home(int(method)),), kind="homing")
