"""LMEE: the local-minimum-of-elastic-energy model of soft-fingered manipulation
(Inoue & Hirai), its solvers, and the analysis around it.

``lmee.simulate(grasp_angle_deg, params=None, step_deg=0.1, solver="exact")`` runs the
paper's protocol and returns a pandas DataFrame; see :mod:`lmee.model.simulation`.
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
}


def __getattr__(name):
    # Lazy so that `import lmee` stays cheap for the hardware side and the CLI.
    if name in _LAZY:
        module, attr = _LAZY[name]
        return getattr(import_module(module), attr)
    raise AttributeError(f"module 'lmee' has no attribute {name!r}")


__all__ = ["simulate", "load_params", "Params", "__version__"]
