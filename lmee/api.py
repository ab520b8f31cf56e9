"""The public API for reanalysis, in ``lmee``'s namespace: find runs in the catalogue, open
them, read their data as tables, fit the hand, judge the paper's end-point claim.

>>> import lmee
>>> found = lmee.runs("campaign=paper", "grasp_angle_deg>=4.8")     # a pandas.DataFrame
>>> run = lmee.open_run(found.path[0])
>>> poses = run.poses()                                            # exactly lmee extract's table

Everything here reads; nothing writes to a run file. Finished, unfinished (``.part``),
failed, archived (format v4) and older run files alike.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np
import pandas as pd

from lmee.errors import InputError

__all__ = ["Run", "open_run", "runs", "identify"]


@dataclass
class Run:
    """A recorded run (open one with :func:`open_run`)."""

    path: Path
    _reader: Any = field(default=None, repr=False)

    @property
    def reader(self):
        """The run file's :class:`lmee.runfile.RunReader`, scanned once."""
        if self._reader is None:
            from lmee.runfile import RunReader

            self._reader = RunReader(self.path).scan()
        return self._reader

    @property
    def metadata(self) -> dict[str, dict]:
        """The run's records: ``run`` (id, grasp angle, step, start), ``hand`` (its
        parameters), ``rig`` (kind, CAN, camera), ``campaign`` and ``calibration`` where
        recorded; each a dict."""
        return dict(self.reader.metadata)

    @property
    def complete(self) -> bool:
        """The file was finished (its summary written), not cut by a crash."""
        return self.reader.complete

    def poses(self, **extract_settings) -> pd.DataFrame:
        """The object's pose in every camera frame: exactly ``lmee extract``'s table
        (``extract_settings``: its ``--set`` keys, e.g. ``vision.threshold=0.4`` as
        ``**{"vision.threshold": 0.4}``)."""
        from lmee.vision.extract import extract_poses, load_extract_settings

        return extract_poses(self.path, load_extract_settings(None, extract_settings or None)).table

    def joint_states(self) -> pd.DataFrame:
        """The measured joint angles: ``t_s`` (from the run's start), ``theta_r_deg``, ``theta_l_deg``."""
        rows = [(m.t_ns, m.data.get("theta_r_deg"), m.data.get("theta_l_deg")) for m in self._json("/hand/joint_state")]
        return self._timed(pd.DataFrame(rows, columns=["t_ns", "theta_r_deg", "theta_l_deg"]))

    def events(self) -> pd.DataFrame:
        """The rig's events (run start and end, operations, holds, faults): ``t_s``, ``kind``,
        ``message`` and the event's other fields as columns."""
        rows = [{"t_ns": m.t_ns, **{k: v for k, v in m.data.items() if k != "timestamp"}}
                for m in self._json("/rig/event")]
        table = pd.DataFrame(rows)
        return self._timed(table if len(table) else pd.DataFrame(columns=["t_ns", "kind", "message"]))

    def frames(self) -> Iterator[tuple[int, np.ndarray]]:
        """The camera frames, in order: ``(t_ns, image)``, the image a mono8 ``uint8`` array
        (the exposure's start as ``t_ns``)."""
        from lmee.runfile import stamp_ns

        r = self.reader
        for topic, t, raw, _rec, _meta in r.walk(["/camera/image"]):
            head, img = r.image(topic, raw)
            yield stamp_ns(head, t), img

    def truth(self) -> pd.DataFrame:
        """What the simulated rig's physics did (``t_s``, ``x_mm``, ``y_mm``,
        ``theta_obj_deg``); a run of a real hand has none (InputError)."""
        from lmee.runfile import truth_table

        table = truth_table(self.reader)
        if not len(table):
            raise InputError(f"{self.path}: no /sim/truth: not a run of the simulated rig")
        return self._timed(table)

    def _json(self, topic: str):
        """A JSON topic's messages, by the reader's one iteration (a finished file's chunk
        indexes: the camera frames are not read)."""
        import json

        from lmee.runfile import RunMessage

        return (RunMessage(t, lt, json.loads(raw)) for t, lt, raw, _, _ in self.reader.walk([topic]))

    def _timed(self, table: pd.DataFrame) -> pd.DataFrame:
        start = (self.metadata.get("run") or {}).get("start_ns")
        t0 = start if start is not None else (int(table["t_ns"].min()) if len(table) else 0)
        table.insert(0, "t_s", (table["t_ns"].astype("int64") - int(t0)) / 1e9)
        return table


def open_run(path: str | os.PathLike) -> Run:
    """Open a run file (its records are read once, when first needed)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such run file")
    run = Run(p)
    run.reader                                   # a file that is not a run says so now
    return run


def runs(*filters: str, catalog: str | None = None, since: str | None = None, until: str | None = None
         ) -> pd.DataFrame:
    """The run catalogue's rows matching every filter (``lmee runs list``'s syntax and errors:
    ``"campaign=paper"``, ``"grasp_angle_deg>=4.8"``, ``"hand.L_mm<90"``, ``"run_id~g7*"``), a
    start in [since, until), oldest first. ``catalog``: its URL or SQLite file (default
    ``$LMEE_CATALOG``, else ``results/catalog.sqlite``). Open a row's run with
    ``lmee.open_run(row.path)``."""
    from lmee.catalog import COLUMNS, Catalog, jsonable, parse_filter

    parsed = [parse_filter(f) for f in filters]
    rows = Catalog(catalog, create=False).query(parsed, since, until)
    return pd.DataFrame([jsonable(r) for r in rows], columns=list(COLUMNS))


def identify(data: Iterable, keys: Iterable[str] = ("hand.L_mm", "hand.d_fi_mm"), params=None,
             step_deg: float | None = None, **options):
    """Fit the hand's geometry (``keys``) to runs, as ``lmee identify`` does: each item of
    ``data`` a :class:`Run`, a run file's path, a pose table's CSV path (``lmee extract``'s)
    or a pose DataFrame (its basic motion from ``step_deg``, else ``df.attrs["protocol_step_deg"]``,
    else 0.1 deg); ``params``: the configured hand (a :class:`lmee.Params` or a file; default
    config/hand.yaml). ``options`` go to :func:`lmee.analysis.identify.identify` (``s_xy_mm``,
    ``bootstrap``, ``profile``, …). Returns its :class:`~lmee.analysis.identify.FitResult`."""
    from lmee.analysis.identify import identify as fit
    from lmee.analysis.identify import load_runs, run_data_from_poses
    from lmee.model.params import Params, load_params

    base = params if isinstance(params, Params) else load_params(params)
    fitted, tables = [], []
    for i, item in enumerate(data):
        if isinstance(item, pd.DataFrame):
            step = step_deg or item.attrs.get("protocol_step_deg") or 0.1
            fitted.append(run_data_from_poses(item, item.attrs.get("name", f"table{i}"), float(step)))
            continue
        p = Path(item.path if isinstance(item, Run) else item)
        if p.suffix == ".mcap":
            run = item if isinstance(item, Run) else open_run(p)
            step = step_deg or (run.metadata.get("run") or {}).get("protocol_step_deg") or 0.1
            name = (run.metadata.get("run") or {}).get("run_id") or p.name.removesuffix(".mcap")
            fitted.append(run_data_from_poses(run.poses(), str(name), float(step)))
        else:
            tables.append((p.stem, p))
    if tables:
        fitted.extend(load_runs(tables, step_deg)[0])
    if not fitted:
        raise InputError("identify: no runs given")
    return fit(fitted, list(keys), base, **options)
