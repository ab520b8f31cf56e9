"""One progress bar for every long command (simulate, extract, rig run)."""

from __future__ import annotations

import sys

__all__ = ["progress_printer"]


def progress_printer(label: str, stream=None):
    """A ``progress(done, total, note="")`` callback drawing a bar on a terminal, else None.

    ``total`` None (an unfinished run file) shows a counter; ``note`` (e.g. the operation)
    stands between the label and the bar.
    """
    stream = stream if stream is not None else sys.stderr
    if not stream.isatty():
        return None
    state = {"last": -1}

    def progress(done: int, total: int | None, note: str = "") -> None:
        head = f"{label} {note:<14} " if note else f"{label} "
        if total is None:
            if done % 50 == 0:
                stream.write(f"\r{head}{done}")
                stream.flush()
            return
        pct = int(100 * done / max(total, 1))
        if pct != state["last"] or done == total:
            state["last"] = pct
            stream.write(f"\r{head}[{'#' * (pct // 4):<25}] {pct:3d}% ({done}/{total})")
            if done == total:
                stream.write("\n")
            stream.flush()

    return progress
