"""The suite leaves the checkout alone: no test writes into it (Snakemake runs in the tests'
own working directories, installs build out of tree, the queue, locks and calibrations live
in the session's temporary folder), so a finished campaign in results/ — its files and
Snakemake's metadata in .snakemake/ — is exactly as it was, and still up to date.

conftest.py takes the checkout's state when the session starts and runs this test last."""

from __future__ import annotations

from conftest import checkout_state


def _diff(before: dict, after: dict) -> list[str]:
    out = [f"new: {k}" for k in sorted(set(after) - set(before))]
    out += [f"gone: {k}" for k in sorted(set(before) - set(after))]
    out += [f"changed: {k} {before[k]} -> {after[k]}" for k in sorted(set(before) & set(after))
            if before[k] != after[k]]
    return out


def test_the_diff_sees_a_new_a_changed_and_a_removed_file():
    before = {"results/paper/fig8.png": ("!!", 10, 1), "results/paper/fit.json": ("!!", 5, 1)}
    after = {"results/paper/fig8.png": ("!!", 10, 2), ".snakemake/metadata/x": ("!!", 1, 1)}
    assert _diff(before, after) == ["new: .snakemake/metadata/x", "gone: results/paper/fit.json",
                                    "changed: results/paper/fig8.png ('!!', 10, 1) -> ('!!', 10, 2)"]


def test_the_suite_leaves_the_checkout_alone(request):
    before = request.config._lmee_checkout_before
    changes = _diff(before, checkout_state())
    assert not changes, "the tests wrote into the checkout:\n" + "\n".join(changes[:40])
