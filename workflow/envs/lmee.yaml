# The software of every rule, for `snakemake --software-deployment-method conda` (e.g. on a
# cluster without the project's .venv). The same pinned, hash-checked versions as `make setup`;
# lmee and hardware themselves are imported from the workflow's source tree.
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - pip:
      - -r ../../requirements.lock
