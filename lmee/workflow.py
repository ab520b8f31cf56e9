"""Glue between the Snakemake workflow's scripts and lmee: a script's logging, its
provenance. Only ``workflow/`` imports this module; nothing in lmee does."""

from __future__ import annotations

import logging
import sys

__all__ = ["script_setup"]


def script_setup(snakemake) -> dict:
    """Send a workflow script's logging (and an uncaught error) to its rule's log file;
    returns the campaign's provenance (``config["_provenance"]``)."""
    logging.basicConfig(filename=str(snakemake.log[0]), level=logging.INFO,
                        format="%(asctime)s %(name)s: %(message)s", force=True)

    from lmee.errors import InputError

    def hook(kind, value, tb):   # the error into the rule's log too
        if issubclass(kind, InputError):       # bad input: one line naming the file, no traceback
            logging.getLogger("lmee.workflow").error("%s", value)
            sys.stderr.write(f"lmee: error: {value}\n")
            return
        logging.getLogger("lmee.workflow").error("failed", exc_info=(kind, value, tb))
        sys.__excepthook__(kind, value, tb)

    sys.excepthook = hook
    return dict(snakemake.config["_provenance"])
