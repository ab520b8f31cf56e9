import pytest

from lmee.errors import ConfigError
from lmee.model.params import PARAMETER_KEYS, PROVENANCES, load_params, parse_overrides, with_overrides


def test_default_file_has_every_key_with_provenance(params):
    assert set(params.as_dict()) == set(PARAMETER_KEYS)
    assert set(params.provenance) == set(PARAMETER_KEYS)
    assert set(params.provenance.values()) <= set(PROVENANCES)
    # The values the paper gives, and the touching condition of Operation 1.
    assert params.hand.a_mm == 20.0 and params.object.W_mm == 49.0
    assert params.provenance["hand.a_mm"] == "paper"
    assert params.provenance["hand.L_mm"] == "calibrated"
    assert params.hand.W_fi_mm - params.hand.d_fi_mm == pytest.approx(params.hand.a_mm + params.object.W_mm / 2)


def test_overrides_replace_one_value_and_mark_it(params):
    p = with_overrides(params, parse_overrides(["hand.L_mm=85", "object.h_mm = 1.5"]))
    assert p.hand.L_mm == 85.0 and p.object.h_mm == 1.5
    assert p.hand.a_mm == params.hand.a_mm
    assert p.provenance["hand.L_mm"] == "assumed"
    assert params.hand.L_mm != 85.0  # the original is frozen and untouched


@pytest.mark.parametrize("item, words", [
    ("hand.Lmm=3", "unknown parameter key 'hand.Lmm'"),
    ("hand.L_mm=abc", "hand.L_mm: expected a number, got 'abc'"),
    ("hand.L_mm=inf", "expected a finite number"),
    ("hand.L_mm=-3", "hand.L_mm must be > 0"),
    ("object.w_mm=30", "object.w_mm must lie inside the object"),
    ("hand.L_mm", "expected KEY=VALUE"),
])
def test_bad_overrides_name_the_key_and_value(params, item, words):
    with pytest.raises(ConfigError, match=words.replace("(", r"\(").replace(")", r"\)")):
        with_overrides(params, parse_overrides([item]))


@pytest.mark.parametrize("text, words", [
    ("hand: [1, 2", "not valid YAML"),
    ("- 1\n- 2\n", "expected a mapping"),
    ("hand: {a_mm: 1}\nobject: {W_mm: 2}\n", "missing parameter"),
    ("hand: {a_mm: {value: 1, provenance: guessed}}\n", "provenance must be one of"),
    ("hand: {a_mm: {valu: 1}}\n", "has no 'value'"),
    ("fingers: {a_mm: 1}\n", "unknown section 'fingers'"),
])
def test_bad_files_name_the_file(tmp_path, text, words):
    f = tmp_path / "hand.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_params(f)
    assert str(f) in str(info.value) and words in str(info.value)
    assert "\n" not in str(info.value)


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot read parameter file"):
        load_params(tmp_path / "nope.yaml")


def test_every_yaml_file_of_the_project_reads_the_same_with_the_c_parser():
    """lmee reads YAML with libyaml's parser where PyYAML has it (lmee.config.safe_loader):
    every YAML file the project ships or tests with must read as PyYAML's Python parser reads
    it, and a broken one must be refused at the same line."""
    import subprocess
    from pathlib import Path

    import yaml

    from lmee.config import parse_yaml, safe_loader

    repo = Path(__file__).resolve().parents[1]
    if safe_loader() is yaml.SafeLoader:
        pytest.skip("this PyYAML has no libyaml: lmee reads with the Python parser")
    files = subprocess.run(["git", "ls-files", "*.yaml", "*.yml"], cwd=repo, capture_output=True, text=True,
                           check=True).stdout.split()
    assert len(files) > 10, files

    def read(text, loader):
        try:
            return list(yaml.load_all(text, Loader=loader))
        except yaml.YAMLError as exc:           # (mkdocs.yml's Python tags: refused by both)
            mark = getattr(exc, "problem_mark", None)
            return type(exc).__name__, mark and (mark.line, mark.column)

    for f in files:
        text = (repo / f).read_text()
        assert read(text, safe_loader()) == read(text, yaml.SafeLoader), f
    broken = "a: 1\nb: [1, 2\nc: 3\n"
    assert read(broken, safe_loader()) == read(broken, yaml.SafeLoader) == ("ParserError", (2, 1))
    with pytest.raises(ConfigError, match="not valid YAML at line 3"):
        parse_yaml("a: 1\nb: [1, 2\nc: 3\n", "x.yaml")
