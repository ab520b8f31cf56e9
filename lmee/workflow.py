"""Glue between the Snakemake workflow's scripts and lmee: a script's logging, its
provenance. Only ``workflow/`` imports this module; nothing in lmee does."""

from __future__ import annotations

import logging
import sys

__all__ = ["script_setup", "ReadWhenUsed"]


class ReadWhenUsed:
    """A value of a results file (``json.load(path)[key]...``), read each time it is used,
    not when the Snakefile is parsed: the report's first page (``workflow/report/workflow.rst``,
    rendered from ``snakemake.config``) shows the claims and the verdict of the run that has
    just finished — with ``--report-after-run`` in the same invocation the files do not exist
    yet at parse time. Before the file exists it is falsy (``{% if claims %}``). It pickles as
    its path and keys (a job's script receives the config)."""

    def __init__(self, path, *keys: str):
        self.path, self.keys = str(path), tuple(keys)

    def value(self):
        import json

        try:
            with open(self.path) as f:
                v = json.load(f)
            for k in self.keys:
                v = v[k]
        except (OSError, ValueError, KeyError, TypeError):
            return None
        return v

    def __bool__(self) -> bool:
        return bool(self.value())

    def __iter__(self):
        return iter(self.value() or ())

    def __len__(self) -> int:
        return len(self.value() or ())

    def __getitem__(self, key):
        v = self.value()
        if v is None:
            raise KeyError(key)
        return v[key]

    def get(self, key, default=None):
        v = self.value()
        return v.get(key, default) if isinstance(v, dict) else default

    def __reduce__(self):
        return (ReadWhenUsed, (self.path, *self.keys))

    def __repr__(self) -> str:
        return f"ReadWhenUsed({self.path!r}, {', '.join(map(repr, self.keys))})"


def script_setup(snakemake) -> dict:
    """Send a workflow script's logging (and an uncaught error) to its rule's log file;
    returns the campaign's provenance (``config["_provenance"]``)."""
    logging.basicConfig(filename=str(snakemake.log[0]), level=logging.INFO,
                        format="%(asctime)s %(name)s: %(message)s", force=True)

    from lmee.diskspace import DiskFull
    from lmee.errors import InputError

    def hook(kind, value, tb):   # the error into the rule's log too
        # bad input, a full disk: one line naming the file (the disk's line the queue worker
        # recognises), no traceback
        if issubclass(kind, (InputError, DiskFull)):
            logging.getLogger("lmee.workflow").error("%s", value)
            sys.stderr.write(f"lmee: error: {value}\n")
            return
        logging.getLogger("lmee.workflow").error("failed", exc_info=(kind, value, tb))
        sys.__excepthook__(kind, value, tb)

    sys.excepthook = hook
    return dict(snakemake.config["_provenance"])
