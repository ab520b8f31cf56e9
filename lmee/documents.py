"""The runner's documents, declared once (the event-model idea, DESIGN.md §8).

Every document the runner (:class:`hardware.runner.Runner`) emits has a ``kind`` from
:data:`KINDS`, a time ``t_ns`` (ns since the epoch, the rig's clock; a frame's: the start of
its exposure) and ``data`` with the fields declared here: name → (type, unit, required).
Subscribers (the run-file recorder, the live view, progress, status, timers) read these and
nothing else; ``kinds`` on a subscriber names the kinds it takes (the runner gives it only
those). :func:`check_document` is the schema's test; with ``LMEE_CHECK_DOCUMENTS=1`` (the
test suite sets it; off in production) the runner and the view check every document they
emit or take, the review's replayed ones too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

__all__ = ["Field", "KINDS", "check_document", "DocumentError", "CHECK_ENV", "checking"]

CHECK_ENV = "LMEE_CHECK_DOCUMENTS"


def checking() -> bool:
    """Whether documents are checked as they are emitted (``LMEE_CHECK_DOCUMENTS=1``)."""
    import os
    return os.environ.get(CHECK_ENV) == "1"


@dataclass(frozen=True)
class Field:
    type: Any                    # a type or tuple of types (None allowed when ``nullable``)
    unit: str = ""
    required: bool = True
    nullable: bool = False
    doc: str = ""


_num = (int, float)
_joints = {"theta_r_deg": Field(_num, "deg"), "theta_l_deg": Field(_num, "deg"),
           "op": Field(int, "", doc="operation 1..7 (0: before the first)"), "cycle": Field(int)}

#: kind → field name → Field
KINDS: dict[str, dict[str, Field]] = {
    "start": {"run_id": Field(str), "plan": Field(str, doc="protocol or homing"),
              "grasp_angle_deg": Field(_num, "deg", required=False),
              "protocol_step_deg": Field(_num, "deg", required=False),
              "rotation_deg": Field(_num, "deg", required=False, doc="Operation 2's rotation (the paper's 20)"),
              "steps": Field(int, "basic motions"), "start_ns": Field(int, "ns"),
              "homing_method": Field(int, required=False),
              "seed": Field(int, required=False, nullable=True), "rig_kind": Field(str, required=False),
              "simulated": Field(bool, required=False), "lmee_version": Field(str, required=False),
              "command": Field(str, required=False),
              "queue_item": Field(str, required=False, doc="the queue item that ran it (QUEUE#ID)")},
    "metadata": {"name": Field(str, doc="run, hand, calibration, rig, campaign, sim_bad_frames, ..."),
                 "values": Field(dict)},
    "calibration_frame": {"image": Field(object, "mono8 array", doc="the checkerboard")},
    "joint_command": {**_joints, "step": Field(int, "basic motion index")},
    "joint_state": dict(_joints),
    "frame": {"image": Field(object, "mono8 array", nullable=True, doc="None: dropped or not usable"),
              "truth": Field(dict, "mm, deg", nullable=True, doc="the simulated rig's object pose"),
              "reason": Field(str, required=False, doc="why there is no image"),
              # a replayed frame (lmee review): measured as it was read, and whether its image is shown
              "measured": Field(object, required=False, nullable=True,
                                doc="a review's measurement of it (lmee.vision.extract.measure_frame)"),
              "with_image": Field(bool, required=False, doc="a review shows its image (every --every-th)")},
    "event": {"kind": Field(str), "message": Field(str), "level": Field(int, "foxglove.Log level 1..5"),
              "file": Field(str), "line": Field(int), "fields": Field(dict)},
    "message": {"topic": Field(str, doc="e.g. /can/frames"), "message": Field(dict)},
    "settled": {},
    "progress": {"done": Field(int, "basic motions"), "total": Field(int, "basic motions"), "op": Field(int),
                 "cycle": Field(int)},
    "status": {"suspended": Field(str, nullable=True, doc="why the hand holds, None when it goes on")},
    "end": {"moves": Field(int, "basic motions"), "frames": Field(int), "dropped": Field(int),
            "error": Field(str, required=False, doc="how the run failed (the hand already stopped, disabled)")},
}


class DocumentError(ValueError):
    """A document that breaks :data:`KINDS`."""


def check_document(kind: str, data: Mapping, t_ns: Any = 0) -> None:
    """Raise :class:`DocumentError` naming the kind and field unless ``data`` is a document
    of ``kind`` as :data:`KINDS` declares it."""
    if kind not in KINDS:
        raise DocumentError(f"unknown document kind {kind!r}; known: {', '.join(KINDS)}")
    if not isinstance(t_ns, int) or isinstance(t_ns, bool):
        raise DocumentError(f"{kind}: t_ns must be an int (ns), got {t_ns!r}")
    fields = KINDS[kind]
    for name, value in data.items():
        if name not in fields:
            raise DocumentError(f"{kind}: undeclared field {name!r}; declared: {', '.join(fields) or 'none'}")
    for name, f in fields.items():
        if name not in data:
            if f.required:
                raise DocumentError(f"{kind}: missing field {name!r}")
            continue
        v = data[name]
        if v is None:
            if not f.nullable:
                raise DocumentError(f"{kind}: field {name!r} is None")
            continue
        bad_bool = isinstance(v, bool) and f.type is not bool and f.type is not object
        if (f.type is not object and not isinstance(v, f.type)) or bad_bool:
            raise DocumentError(f"{kind}: field {name!r} is {type(v).__name__}, declared {f.type}")
