"""The front door (issue 41): the README is short and every command in it is one the project
takes as written; the generated reference pages are up to date with the code; every
benchmark has its place in docs/performance.md."""

from __future__ import annotations

import io
import re
import shlex
from contextlib import redirect_stderr
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"


def _blocks(text: str):
    """(language, body) of every fenced code block."""
    return re.findall(r"^```(\w*)\n(.*?)^```", text, flags=re.M | re.S)


def _make_targets() -> set[str]:
    return set(re.findall(r"^([a-z][a-z-]*):", (REPO / "Makefile").read_text(), flags=re.M))


def test_the_readme_is_a_front_door_whose_commands_run_as_written():
    from lmee.cli import build_parser

    text = README.read_text()
    assert len(text.splitlines()) <= 250
    assert "simulated" in text.lower() and "not* the LMEE solver" in text
    parser, seen = build_parser(), {"make": 0, "lmee": 0, "python": 0}
    for lang, body in _blocks(text):
        if lang == "python":
            compile(body, "README.md", "exec")
            seen["python"] += 1
            continue
        for line in body.splitlines():
            if " | " in line:                             # the commands table: a list of actions
                continue
            words = shlex.split(line.split(" #")[0].split(" > ")[0]) if line.strip() else []
            if not words or words[0] not in ("make", "lmee", ".venv/bin/lmee"):
                continue                                  # the command table, a layout, ...
            if words[0] == "make":
                assert words[1] in _make_targets(), line
                seen["make"] += 1
            elif len(words) > 1:
                try:
                    parser.parse_args(words[1:])
                except SystemExit:
                    raise AssertionError(f"README: {line!r} is not a command lmee takes") from None
                seen["lmee"] += 1
                for w in words[1:]:                       # files it names are in the checkout
                    if w.endswith((".yaml", ".py")) and "/" in w:
                        assert (REPO / w).is_file(), w
    assert seen["make"] >= 4 and seen["lmee"] >= 7 and seen["python"] >= 1, seen
    for target in re.findall(r"\]\(((?:docs/|CHANGELOG)[^)#]*)", text):
        assert (REPO / target).exists(), target


def test_the_generated_reference_is_that_of_the_code():
    import importlib.util

    spec = importlib.util.spec_from_file_location("gen_reference", REPO / "docs" / "gen_reference.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    err = io.StringIO()
    with redirect_stderr(err):
        assert gen.main(["--check"]) == 0, err.getvalue()
    cli = (REPO / "docs" / "reference" / "cli.md").read_text()
    for command in ("lmee serve", "lmee tokens add", "lmee queue run", "lmee runs list", "lmee identify"):
        assert f"## `{command}`" in cli, command
    config = (REPO / "docs" / "reference" / "config.md").read_text()
    assert "| `grasp_angles_deg` | array of number | `[2.4, 3.6, 4.8, 6.0, 7.2]` | deg |" in config


def test_every_benchmark_has_its_place_in_performance():
    bench = re.search(r"^bench:.*?\n((?:\t.*\n)+)", (REPO / "Makefile").read_text(), flags=re.M).group(1)
    scripts = re.findall(r"benchmarks/\w+\.py", bench)
    perf = (REPO / "docs" / "performance.md").read_text()
    assert scripts and all(f"`{s}`" in perf for s in scripts), [s for s in scripts if f"`{s}`" not in perf]
