"""LMEE: the local-minimum-of-elastic-energy model of soft-fingered manipulation
(Inoue & Hirai), its solvers, and the analysis around it.

The public API (everything else is internal and may change):

- ``lmee.runs(*filters, catalog=None, since=None, until=None)`` — the run catalogue's rows
  as a pandas DataFrame (``lmee runs list``'s filters);
- ``lmee.open_run(path)`` — a :class:`lmee.Run`: ``.metadata``, ``.poses()``,
  ``.joint_states()``, ``.events()``, ``.frames()``, ``.truth()``;
- ``lmee.simulate(grasp_angle_deg, params=None, step_deg=0.1, solver="exact")`` — the
  paper's protocol in the LMEE model, a DataFrame (:mod:`lmee.model.simulation`);
- ``lmee.identify(runs_or_tables, keys, params=None, ...)`` — the hand's geometry fitted;
- ``lmee.load_params``, ``lmee.Params`` — the hand's parameters;
- the end-point claim's measures: ``lmee.op_ends``, ``lmee.endpoint_table``,
  ``lmee.simulated_end_points``, ``lmee.claim_verdict``.
"""

from importlib import import_module
from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("lmee")
except PackageNotFoundError:  # pragma: no cover - running from a bare checkout
    __version__ = "0+unknown"

_LAZY = {
    "simulate": ("lmee.model.simulation", "simulate"),
    "load_params": ("lmee.model.params", "load_params"),
    "Params": ("lmee.model.params", "Params"),
    "open_run": ("lmee.api", "open_run"),
    "runs": ("lmee.api", "runs"),
    "Run": ("lmee.api", "Run"),
    "identify": ("lmee.api", "identify"),
    "op_ends": ("lmee.analysis.endpoints", "op_ends"),
    "endpoint_table": ("lmee.analysis.endpoints", "endpoint_table"),
    "simulated_end_points": ("lmee.analysis.endpoints", "simulated_end_points"),
    "claim_verdict": ("lmee.analysis.endpoints", "claim_verdict"),
}


def __getattr__(name):
    # Lazy so that `import lmee` stays cheap for the hardware side and the CLI.
    if name in _LAZY:
        module, attr = _LAZY[name]
        return getattr(import_module(module), attr)
    raise AttributeError(f"module 'lmee' has no attribute {name!r}")


__all__ = ["runs", "open_run", "Run", "simulate", "identify", "load_params", "Params", "op_ends", "endpoint_table",
           "simulated_end_points", "claim_verdict", "__version__"]


def __dir__():
    return sorted(__all__)
