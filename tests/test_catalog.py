"""The run catalogue (lmee.catalog, ``lmee runs``): rows from the runs' summaries and
metadata, filters, re-indexing, bad files, on SQLite."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from lmee.catalog import Catalog, parse_filter, run_files, run_row
from lmee.cli import main
from lmee.errors import InputError

DATA = Path(__file__).resolve().parent / "data"


@pytest.fixture(scope="module", params=["sqlite", pytest.param("postgresql", marks=pytest.mark.slow)])
def catalog_url(request, tmp_path_factory):
    """The catalogue's URL: an SQLite file, and a real PostgreSQL server this test starts on
    127.0.0.1 (skipped where PostgreSQL is not installed; on CI, LMEE_REQUIRE_POSTGRES, a failure;
    in make test, not test-fast, as the queue's)."""
    d = tmp_path_factory.mktemp(request.param)
    if request.param == "sqlite":
        yield f"sqlite:///{d / 'cat.sqlite'}"
        return
    from runs import postgres_server

    yield from postgres_server()


@pytest.fixture(scope="module")
def archive(tmp_path_factory):
    """v1 and v2 fixtures, a v3 run with a hold, a failed one, a cut part file, corrupt and foreign files."""
    from runs import synthetic_poses, write_synthetic_run

    d = tmp_path_factory.mktemp("archive")
    shutil.copy(DATA / "lmee-run-v1.mcap", d / "old-v1.mcap")
    (d / "2025").mkdir()
    shutil.copy(DATA / "lmee-run-v2.mcap", d / "2025" / "v2.mcap")
    holds = {4: [("suspended", "interlock open", {"step": 4})], 6: [("resumed", "", {})]}
    run = write_synthetic_run(d / "held.mcap", synthetic_poses(12), events=holds,
                              metadata={"campaign": {"campaign": "nightly-3", "rig": "lab-2", "config_hash": "abc"}})
    data = run.read_bytes()
    (d / "cut.part.mcap").write_bytes(data[: len(data) // 2])
    (d / "corrupt.mcap").write_bytes(data[:64] + os.urandom(4000))
    (d / "foreign.mcap").write_bytes(b"not an mcap file at all")
    failed = d / "bad.failed.mcap"
    shutil.copy(run, failed)
    return d


def test_rows_come_from_the_summary_and_metadata(archive):
    row = run_row(archive / "held.mcap")
    assert row["state"] == "complete" and row["format_version"] == 3 and row["frames"] == 12
    assert row["campaign"] == "nightly-3" and row["rig"] == "lab-2" and row["config_hash"] == "abc"
    assert row["suspensions"] == 1 and row["suspension_reasons"] == ["interlock open"] and row["faults"] == 0
    assert row["counts"]["/camera/image"] == 12 and row["duration_s"] > 0
    v1 = run_row(archive / "old-v1.mcap")
    assert v1["format_version"] == 1 and v1["run_id"] == "v1-run" and v1["grasp_angle_deg"] == 4.8
    assert v1["calibration_method"] == "checkerboard" and v1["hand"]["hand.L_mm"] == pytest.approx(81.99)
    assert run_row(archive / "bad.failed.mcap")["state"] == "failed"
    cut = run_row(archive / "cut.part.mcap")
    assert cut["state"] == "partial" and 0 < cut["frames"] < 12
    for name in ("corrupt.mcap", "foreign.mcap"):
        bad = run_row(archive / name)
        assert bad["state"] == "unreadable" and bad["reason"], name
    assert row["end_utc"] > row["start_utc"]
    assert row["rotation_deg"] == 20.0 and v1["rotation_deg"] == 20.0      # recorded before it was kept: 20


def test_index_list_show_and_reindex(archive, catalog_url, tmp_path, capsys):
    """The same on SQLite and on a PostgreSQL server (one code, by URL)."""
    url = catalog_url
    capsys.readouterr()
    # the corrupt and the foreign file: each named, and the exit says that some could not be read;
    # a plain postgresql:// URL (as PostgreSQL users write it) uses psycopg 3, the installed driver
    plain = url.replace("postgresql+psycopg://", "postgresql://")
    assert main(["runs", "--catalog", plain, "index", str(archive)]) == 1
    named = capsys.readouterr().err
    assert f"{archive / 'corrupt.mcap'}: unreadable" in named and f"{archive / 'foreign.mcap'}: unreadable" in named
    cat = Catalog(url)
    assert cat.count() == 7
    got = {r["path"].split("/")[-1]: r for r in cat.query()}
    assert got["foreign.mcap"]["state"] == "unreadable" and got["v2.mcap"]["format_version"] == 2
    # filters
    q = [parse_filter(f) for f in ("grasp_angle_deg>=4.8", "state=complete")]
    assert sorted(r["run_id"] for r in cat.query(q)) == ["v1-run", "v2"]
    nightly = cat.query([parse_filter("campaign~nightly-*"), parse_filter("suspensions=1")])
    assert {Path(r["path"]).name for r in nightly} >= {"held.mcap", "bad.failed.mcap"}
    assert all(r["campaign"] == "nightly-3" and r["suspensions"] == 1 for r in nightly)
    assert cat.query([parse_filter("campaign~daily-*")]) == []
    assert {Path(r["path"]).name for r in cat.query([parse_filter("hand.L_mm<82")])} >= {"old-v1.mcap", "v2.mcap"}
    assert cat.query([parse_filter("hand.L_mm>90")]) == []
    # start times: v1 2026-12-15T17:50:40.864Z, v2 2026-12-16T14:21:08.671Z, the synthetic runs
    # (held, its failed copy and its cut part) 2023-11-14T22:13:20Z; a file that does not say
    # (corrupt, foreign) is in no time window
    def names(**window):
        return sorted(Path(r["path"]).name for r in cat.query(**window))

    assert names(since="2026-12-16") == ["v2.mcap"]
    assert names(since="2026-12-15", until="2026-12-16") == ["old-v1.mcap"]
    assert names(since="2026-12-15T17:50:40.865Z") == ["v2.mcap"]             # to the millisecond
    assert names(until="2026-01-01") == ["bad.failed.mcap", "cut.part.mcap", "held.mcap"]
    capsys.readouterr()
    assert main(["runs", "--catalog", url, "list", "rig=lab-2", "state=complete", "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert [Path(r["path"]).name for r in listed] == ["held.mcap"] and set(listed[0]) >= {"hand", "counts", "state"}
    assert main(["runs", "--catalog", url, "show", "v1-run"]) == 0
    assert json.loads(capsys.readouterr().out)[0]["format_version"] == 1
    # re-indexing: unchanged files skipped, a changed one updated, a vanished one missing (kept)
    (archive / "2025" / "v2.mcap").rename(tmp_path / "moved.mcap")
    try:
        st = (archive / "held.mcap").stat()
        os.utime(archive / "held.mcap", ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))     # touched
        again = Catalog(url)
        assert again.index(run_files([str(archive)])) == {"added": 0, "updated": 1, "unchanged": 5,
                                                           "unreadable": 0, "missing": 0, "problems": []}
        assert again.mark_missing([archive]) == 1 and again.mark_missing([archive]) == 0
        rows = {Path(r["path"]).name: r for r in Catalog(url).query()}
        assert rows["v2.mcap"]["state"] == "missing" and len(rows) == 7
    finally:
        (tmp_path / "moved.mcap").rename(archive / "2025" / "v2.mcap")


def test_a_catalogue_of_an_older_lmee_gains_the_new_columns_and_reads_its_runs_again(archive, tmp_path):
    """An older lmee's catalogue (no rotation_deg column): opening it adds the column, and the
    next index reads every file again (their size and mtime unchanged) to fill it."""
    import sqlite3

    from lmee.catalog import Catalog

    db = tmp_path / "old.sqlite"
    url = f"sqlite:///{db}"
    files = [archive / "held.mcap", archive / "old-v1.mcap"]
    Catalog(url, create=True).index(files)
    with sqlite3.connect(db) as c:
        c.execute("ALTER TABLE runs DROP COLUMN rotation_deg")
    cat = Catalog(url)
    assert cat.index(files) == {"added": 0, "updated": 2, "unchanged": 0, "unreadable": 0, "missing": 0,
                                "problems": []}
    from lmee.catalog import parse_filter
    assert [r["rotation_deg"] for r in cat.query([parse_filter("rotation_deg=20")])] == [20.0, 20.0]
    assert cat.index(files)["unchanged"] == 2


def test_bad_queries_are_one_line(tmp_path, capsys):
    url = f"sqlite:///{tmp_path / 'none.sqlite'}"
    assert main(["runs", "--catalog", url, "list"]) == 2
    assert "no catalogue here" in capsys.readouterr().err
    for bad, says in (("colour=red", "unknown key 'colour'"), ("grasp_angle_deg", "expected KEY OP VALUE"),
                      ("grasp_angle_deg=abc", "takes a number"), ("frames~1*", "needs a text key")):
        with pytest.raises(InputError, match=says):
            parse_filter(bad)
    assert main(["runs", "--catalog", str(tmp_path / "x.sqlite"), "index", str(tmp_path / "nothing-here")]) == 2
    assert "no such file or folder" in capsys.readouterr().err


@pytest.mark.slow          # a rig run (~5 s); the failed-run case is in test_rig's fault test
def test_a_run_recorded_on_a_rig_named_bench_is_catalogued(tmp_path, monkeypatch):
    """``lmee rig run`` adds its run to a configured catalogue: the rig's own name (a sim rig
    called ``bench``, its config file), the queue item that ran it, complete."""
    repo = Path(__file__).resolve().parents[1]
    (tmp_path / "bench.yaml").write_text((repo / "hardware" / "rigs" / "sim.yaml").read_text())
    monkeypatch.setenv("LMEE_CATALOG", str(tmp_path / "cat.sqlite"))
    monkeypatch.setenv("LMEE_QUEUE_ITEM", "q.sqlite#7")
    monkeypatch.setenv("LMEE_RIG_LOCK_DIR", str(tmp_path))
    out = tmp_path / "r.mcap"
    assert main(["rig", "run", "--rig", "sim", "--config", str(tmp_path / "bench.yaml"), "--grasp-angle", "4.8",
                 "--step", "2", "--set", f"can.channel=cat-{os.getpid()}", "--set", "sim.speed=50", "-o", str(out)]) == 0
    (row,) = Catalog(str(tmp_path / "cat.sqlite")).query([parse_filter("rig=bench")])
    assert row["path"] == str(out) and row["state"] == "complete" and row["rig_kind"] == "sim"
    assert row["queue_item"] == "q.sqlite#7" and row["grasp_angle_deg"] == 4.8 and row["frames"] > 10


def test_a_query_selection_is_frozen_with_hashes_and_a_changed_file_is_named(archive, tmp_path):
    import hashlib

    from lmee.campaign import MANIFEST, frozen_selection, plan_runs
    from lmee.errors import ConfigError

    mine = tmp_path / "runs"
    mine.mkdir()
    for name in ("old-v1.mcap", "held.mcap"):
        shutil.copy(archive / name, mine / name)
    url = f"sqlite:///{tmp_path / 'cat.sqlite'}"
    Catalog(url).index(run_files([str(mine)]))
    cfg = {"campaign": "re", "results": str(tmp_path / "results"),
           "archive": {"query": ["state=complete", "grasp_angle_deg>=4.8"], "catalog": url}}
    runs = plan_runs(cfg)
    assert [r.run_id for r in runs] == ["old-v1"] and runs[0].grasp_angle_deg == 4.8
    doc = json.loads((tmp_path / "results" / "re" / MANIFEST).read_text())
    (e,) = doc["runs"]
    assert e["sha256"] == hashlib.sha256((mine / "old-v1.mcap").read_bytes()).hexdigest() and e["run_id"] == "v1-run"
    # a file added to the catalogue later does not join a frozen selection
    shutil.copy(archive / "2025" / "v2.mcap", mine / "v2.mcap")
    Catalog(url).index(run_files([str(mine)]))
    assert [r.run_id for r in plan_runs(cfg)] == ["old-v1"]
    # touched but the same bytes: still used; changed bytes: named, not used
    os.utime(mine / "old-v1.mcap", ns=(1, 2))
    assert frozen_selection(cfg) == doc["runs"]
    data = bytearray((mine / "old-v1.mcap").read_bytes())
    data[5000] ^= 0xFF
    (mine / "old-v1.mcap").write_bytes(bytes(data))
    with pytest.raises(ConfigError, match=r"old-v1.mcap changed since the selection was frozen"):
        plan_runs(cfg)
    with pytest.raises(ConfigError, match="froze the selection of query"):
        plan_runs({**cfg, "archive": {**cfg["archive"], "query": ["state=complete"]}})
    fresh = {**cfg, "campaign": "other"}
    for query, says in ((["colour=red"], "archive.query: filter 'colour=red': unknown key"),
                        (["grasp_angle_deg>90"], "matched no runs")):
        with pytest.raises(ConfigError, match=says):
            plan_runs({**fresh, "archive": {"query": query, "catalog": url}})


def test_two_indexers_at_once_do_not_fail(archive, tmp_path, monkeypatch):
    """The rig PC adds a run while someone indexes the same folder: the row another process
    inserted after this one read the catalogue is updated, not an error."""
    import lmee.catalog as C

    url = f"sqlite:///{tmp_path / 'cat.sqlite'}"
    other = Catalog(url)
    real = C.run_row

    raced = []

    def racing(path, **kw):
        row = real(path, **kw)
        if not raced:                             # the other process, between our read and our write
            raced.append(path)
            other.index([Path(path)])
        return row

    monkeypatch.setattr(C, "run_row", racing)
    got = Catalog(url).index([archive / "held.mcap"])
    assert got["updated"] == 1 and got["added"] == 0 and Catalog(url).count() == 1
