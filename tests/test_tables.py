"""Tables: plain CSV any reader opens, and a Frictionless datapackage.json beside them."""

from __future__ import annotations

import json
import multiprocessing as mp

import numpy as np
import pandas as pd
import pytest
from frictionless import validate

from lmee.errors import InputError
from lmee.tables import read_table, table_info, write_table


def _table(n=5):
    return pd.DataFrame({"op": np.arange(n, dtype=np.int64), "x_mm": np.linspace(0, 1, n), "ok": [True] * n,
                         "reason": [""] * (n - 1) + ["marker touches the border"],
                         "theta_obj_deg": [np.nan] + [0.5] * (n - 1)})


def test_plain_csv_with_a_valid_descriptor(tmp_path):
    t = _table()
    write_table(t, tmp_path / "a.csv", provenance={"rig": "sim", "simulated": True}, run={"run_id": "r1"})
    back = pd.read_csv(tmp_path / "a.csv")                  # no options: a header row, then data
    assert list(back.columns) == list(t.columns) and len(back) == len(t)
    assert np.allclose(back["x_mm"], t["x_mm"]) and back["ok"].all() and np.isnan(back["theta_obj_deg"][0])
    doc = json.loads((tmp_path / "datapackage.json").read_text())
    fields = {f["name"]: f for f in doc["resources"][0]["schema"]["fields"]}
    assert fields["op"]["type"] == "integer" and fields["ok"]["type"] == "boolean"
    assert fields["x_mm"] == {"name": "x_mm", "type": "number", "unit": "mm",
                              "description": "object centre x in the hand frame, from the start"}
    assert fields["theta_obj_deg"]["unit"] == "deg" and fields["reason"]["type"] == "string"
    assert table_info(tmp_path / "a.csv") == {"provenance": {"rig": "sim", "simulated": True}, "run": {"run_id": "r1"}}
    report = validate(str(tmp_path / "datapackage.json"))
    assert report.valid, report.flatten(["type", "note"])


def test_a_wrong_type_fails_the_validator(tmp_path):
    """The descriptor says what the columns are: a table that breaks it is caught."""
    write_table(_table(), tmp_path / "a.csv")
    text = (tmp_path / "a.csv").read_text().splitlines()
    text[2] = "x," + text[2].split(",", 1)[1]               # op is an integer column
    (tmp_path / "a.csv").write_text("\n".join(text) + "\n")
    assert not validate(str(tmp_path / "datapackage.json")).valid


def _writer(args):
    folder, i = args
    write_table(_table(3 + i % 3), f"{folder}/t{i}.csv", provenance={"i": i})


def test_parallel_writers_keep_every_entry_and_rewrites_replace(tmp_path):
    with mp.get_context("fork").Pool(4) as pool:
        pool.map(_writer, [(str(tmp_path), i) for i in range(16)])
    doc = json.loads((tmp_path / "datapackage.json").read_text())
    assert sorted(r["path"] for r in doc["resources"]) == sorted(f"t{i}.csv" for i in range(16))
    write_table(_table(2), tmp_path / "t3.csv", provenance={"i": "again"})
    (tmp_path / "t4.csv").unlink()                          # a table deleted: its entry goes at the next write
    write_table(_table(2), tmp_path / "t5.csv")
    doc = json.loads((tmp_path / "datapackage.json").read_text())
    paths = [r["path"] for r in doc["resources"]]
    assert len(paths) == 15 and "t4.csv" not in paths and paths.count("t3.csv") == 1
    assert table_info(tmp_path / "t3.csv")["provenance"] == {"i": "again"}
    assert validate(str(tmp_path / "datapackage.json")).valid


def test_older_commented_tables_still_read(tmp_path):
    p = tmp_path / "old.csv"
    p.write_text('# data: SIMULATED rig | lmee 0.1.0\n# run: {"protocol_step_deg": 0.5}\nop,x_mm\n1,2.5\n')
    assert read_table(p)["x_mm"].tolist() == [2.5]
    assert table_info(p) == {"run": {"protocol_step_deg": 0.5}}
    with pytest.raises(InputError, match="missing.csv"):
        read_table(tmp_path / "missing.csv")
    with pytest.raises(InputError, match="does not exist"):
        write_table(_table(), tmp_path / "no" / "where.csv")
