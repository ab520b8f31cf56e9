"""`lmee simulate` as a user runs it, and the same as a Python API."""

import os
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

import lmee
from lmee.errors import InputError
from lmee.model.simulation import COLUMNS


def lmee_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "lmee.cli", *args], capture_output=True, text=True,
                          cwd=cwd, env={**os.environ, "PYTHONWARNINGS": "ignore"})


def test_simulate_writes_the_table(tmp_path):
    out = tmp_path / "sim.csv"
    r = lmee_cli("simulate", "--grasp-angle", "3.6", "--step", "0.2", "-o", str(out), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    table = pd.read_csv(out)
    assert list(table.columns) == list(COLUMNS)
    assert table["contact"].all() and set(table["status"]) == {"ok"}
    api = lmee.simulate(3.6, step_deg=0.2)
    assert np.allclose(table["x_mm"], api["x_mm"], atol=1e-9)
    assert np.allclose(table["theta_obj_deg"], api["theta_obj_deg"], atol=1e-9)
    assert not list(tmp_path.glob(".*part*"))


def test_set_overrides_a_parameter(tmp_path):
    out = tmp_path / "sim.csv"
    assert lmee_cli("simulate", "--grasp-angle", "3.6", "--set", "hand.L_mm=90", "-o", str(out)).returncode == 0
    longer = pd.read_csv(out)
    default = lmee.simulate(3.6)
    end = lambda t: t.loc[t["op"] == 2, "x_mm"].iloc[-1]
    assert end(longer) < end(default) - 2.0    # longer fingers carry the object further


@pytest.mark.slow          # in make test; test-fast keeps a sibling of it
def test_nelder_mead_from_the_cli(tmp_path):
    out = tmp_path / "nm.csv"
    r = lmee_cli("simulate", "--grasp-angle", "2.4", "--step", "1", "--solver", "nelder-mead", "-o", str(out))
    assert r.returncode == 0, r.stderr
    nm = pd.read_csv(out)
    ex = lmee.simulate(2.4, step_deg=1.0)
    assert np.abs(nm["x_mm"] - ex["x_mm"]).max() < 1e-6


@pytest.mark.parametrize("args, words", [
    (["--grasp-angle", "20"], "grasp angle 20 deg is out of range"),
    (["--grasp-angle", "-1"], "grasp angle -1 deg is out of range"),
    (["--grasp-angle", "3", "--step", "0"], "step 0.0 deg is out of range"),
    (["--grasp-angle", "3", "--set", "hand.Q=1"], "unknown parameter key 'hand.Q'"),
    (["--grasp-angle", "3", "--set", "hand.E_MPa=soft"], "hand.E_MPa: expected a number, got 'soft'"),
    (["--grasp-angle", "3", "--config", "missing.yaml"], "missing.yaml: cannot read parameter file"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, monkeypatch, capsys, args, words):
    """Through the CLI's entry point in this process (the first case also as its own process:
    what a user's shell sees)."""
    from lmee.cli import main

    out = tmp_path / "sim.csv"
    out.write_text("recorded before\n")
    monkeypatch.chdir(tmp_path)
    if args == ["--grasp-angle", "20"]:
        r = lmee_cli("simulate", *args, "-o", str(out), cwd=tmp_path)
        code, err = r.returncode, r.stderr
    else:
        code, err = main(["simulate", *args, "-o", str(out)]), capsys.readouterr().err
    assert code == 2
    assert words in err and err.count("\n") == 1, err
    assert out.read_text() == "recorded before\n"     # nothing already there is lost


def test_usage_errors_exit_2():
    r = lmee_cli("simulate", "--grasp-angle", "abc", "-o", "x.csv")
    assert r.returncode == 2 and "invalid float value" in r.stderr


def test_api_defaults_and_errors(params):
    table = lmee.simulate(4.8)
    # 48 steps in and out (Operations 1, 7), 200 for each 20 deg, 400 for each 40 deg.
    assert len(table) == 2 * 48 + 2 * 200 + 6 * 400
    assert table["op"].tolist()[0] == 1 and table["op"].tolist()[-1] == 7
    with pytest.raises(InputError, match="solver 'fast' is unknown"):
        lmee.simulate(4.8, solver="fast")
    with pytest.raises(InputError, match="out of range"):
        lmee.simulate(0.0, params=params)
    with pytest.raises(InputError, match="grasp angle '4.8' deg"):
        lmee.simulate("4.8")
    # NumPy scalars are numbers too.
    assert len(lmee.simulate(np.float32(4.8), step_deg=np.int64(1))) == len(lmee.simulate(4.8, step_deg=1.0))


def test_every_commands_help_reads_as_written():
    """Each command's --help, nested ones included: argparse %-formats help strings but not
    descriptions, so a literal "%%" or an unformatted "%(" shows where one was escaped wrongly."""
    import argparse

    from lmee.cli import build_parser

    def parsers(p):
        yield p
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for sub in a.choices.values():
                    yield from parsers(sub)

    seen = 0
    for p in parsers(build_parser()):
        text = p.format_help()
        assert "%%" not in text and "%(" not in text, p.prog
        seen += 1
    assert seen > 20
