"""Imported first by every rule script: lmee and hardware come from this workflow's source
tree (the conda environment of workflow/envs/lmee.yaml holds only their dependencies).
Snakemake puts a local script's folder on sys.path, so this module is found; it is the one
place the path is set."""
import sys
from pathlib import Path

_ROOT = str(Path(__file__).resolve().parents[2])
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)
