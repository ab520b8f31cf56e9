"""The suite leaves the checkout alone: no test writes into it (Snakemake runs in the tests'
own working directories, installs build out of tree, hypothesis, the queue, locks and
calibrations live in the session's temporary folder), so a finished campaign in results/ — its
files and Snakemake's metadata in .snakemake/ — is exactly as it was, and still up to date.

conftest.py takes the checkout's state when the session starts (`checkout_state`: every file
git does not track cleanly, with its size and mtime) and compares it when the session ends
(in the controller, after every xdist worker): a difference fails the run, naming the files.
This module tests the reading and the comparison."""

from __future__ import annotations

from conftest import checkout_diff


def test_the_diff_sees_a_new_a_changed_and_a_removed_file():
    before = {"results/paper/fig8.png": ("!!", 10, 1), "results/paper/fit.json": ("!!", 5, 1)}
    after = {"results/paper/fig8.png": ("!!", 10, 2), ".snakemake/metadata/x": ("!!", 1, 1)}
    assert checkout_diff(before, after) == ["new: .snakemake/metadata/x", "gone: results/paper/fit.json",
                                            "changed: results/paper/fig8.png ('!!', 10, 1) -> ('!!', 10, 2)"]
    assert checkout_diff(before, dict(before)) == []


def test_the_state_names_an_untracked_file_and_skips_python_caches(tmp_path, monkeypatch):
    import subprocess

    import conftest

    subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
    (tmp_path / "tracked.txt").write_text("x")
    subprocess.run(["git", "-C", str(tmp_path), "add", "tracked.txt"], check=True)
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "run.mcap").write_bytes(b"1234")
    (tmp_path / "__pycache__").mkdir()
    (tmp_path / "__pycache__" / "m.pyc").write_bytes(b"")
    monkeypatch.setattr(conftest, "REPO", tmp_path)
    state = conftest.checkout_state()
    assert set(state) == {"tracked.txt", "results/run.mcap"} and state["results/run.mcap"][1] == 4
