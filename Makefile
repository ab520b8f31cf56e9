# One command per job; each sets up the local virtual environment on first use.
#   make reproduce  the paper reproduction on the simulated rig, its report included (results/paper/)
#   make test       run the test suite (fast tests and the slow ones)
#   make test-fast  skip tests marked slow
#   make soak       the lab's chaos soak: faults injected for SOAK_S seconds (default 600), seed SEED
#   make bench      print the benchmark ratios
#   make docs       the documentation site -> site/ (the reference pages generated from the code first)
#   make lock       re-resolve requirements.lock from pyproject.toml (needs the network)

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

GRASP_ANGLES := 2.4 3.6 4.8 6.0 7.2
OUT          := results/paper

.PHONY: setup reproduce test test-fast soak bench docs lock clean

setup: $(STAMP)

# uv (hash-pinned in requirements-uv.lock) installs the locked wheels, their hashes checked and
# their bytecode compiled as pip would: ~30 s where pip took ~2 min on a fresh machine
UV := $(BIN)/uv pip install --quiet --python $(BIN)/python --no-deps
UV_VERSION := 0.13.15

$(STAMP): requirements.lock requirements-uv.lock pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --require-hashes --no-deps -r requirements-uv.lock
	$(UV) --require-hashes --compile-bytecode -r requirements.lock
	$(UV) -e .
	@touch $@

reproduce: $(STAMP)
	PATH="$(CURDIR)/$(BIN):$$PATH" $(BIN)/snakemake --profile workflow/profiles/default --report $(OUT)/report.html --report-after-run
	@echo "outputs in $(OUT)/ (report: $(OUT)/report.html)"

# Bytecode cached under .venv/pycache (not beside the sources), also where the environment says
# PYTHONDONTWRITEBYTECODE: the suite starts hundreds of lmee and Snakemake processes, each of
# which would otherwise compile lmee from source (and pytest rewrite every test file) again
# One BLAS thread a process, as Snakemake gives each job of one thread: three workers on two
# cores, a fit's OpenBLAS threads only spin against the others (the corners' identification
# test alone: 23.6 s, 38.8 s of CPU on two threads; 27.6 s, 26.1 s on one)
PYTEST := env -u PYTHONDONTWRITEBYTECODE PYTHONPYCACHEPREFIX=$(CURDIR)/$(VENV)/pycache OPENBLAS_NUM_THREADS=1 \
	OMP_NUM_THREADS=1 $(BIN)/python -m pytest
# pytest-xdist, the longest work first (tests/conftest.py: a module with a module-scoped fixture
# on one worker, every other test on its own), three workers on the two cores: the tests wait on
# the bus, timeouts and their own processes a quarter of the time (test-fast on 2 workers: 93 s,
# 1.5 cores busy; on 3: 76 s; on 4: 76 s)
XDIST      := --dist loadgroup --no-loadscope-reorder
PYTEST_PAR := -n 3 $(XDIST)

test: $(STAMP)
	$(PYTEST) $(PYTEST_PAR)

test-fast: $(STAMP)
	$(PYTEST) $(PYTEST_PAR) -m "not slow"

# tests/soak.py: a PostgreSQL, lmee serve and three rig PCs of its own; needs root (unshare, mount)
SOAK_S ?= 600
SEED   ?= 1
soak: $(STAMP)
	env -u PYTHONDONTWRITEBYTECODE PYTHONPYCACHEPREFIX=$(CURDIR)/$(VENV)/pycache OPENBLAS_NUM_THREADS=1 \
		$(BIN)/python tests/soak.py --seconds $(SOAK_S) --seed $(SEED)

bench: $(STAMP)
	$(BIN)/python benchmarks/solver.py
	$(BIN)/python benchmarks/vision.py
	$(BIN)/python benchmarks/runfile.py
	$(BIN)/python benchmarks/can.py
	$(BIN)/python benchmarks/rig.py
	$(BIN)/python benchmarks/lab_queue.py
	$(BIN)/python benchmarks/lab_take.py
	$(BIN)/python benchmarks/view.py
	$(BIN)/python benchmarks/catalog.py
	$(BIN)/python benchmarks/adaptive.py
	$(BIN)/python benchmarks/serve.py

# the reference pages from the code (docs/gen_reference.py), then MkDocs in strict mode: a broken
# link or anchor, or a page left out of the navigation, fails the build
docs: $(STAMP)
	$(BIN)/python docs/gen_reference.py
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --quiet
	@echo "the site is in site/ (open site/index.html)"

lock:
	@test -x $(VENV)-tools/bin/pip-compile || ($(PYTHON) -m venv $(VENV)-tools && $(VENV)-tools/bin/pip install --quiet pip-tools)
	$(VENV)-tools/bin/pip-compile --quiet --strip-extras --generate-hashes --extra test --extra cluster --extra docs --output-file requirements.lock pyproject.toml
	echo "uv==$(UV_VERSION)" > $(VENV)-tools/uv.in
	$(VENV)-tools/bin/pip-compile --quiet --strip-extras --generate-hashes --no-header --output-file requirements-uv.lock.new $(VENV)-tools/uv.in
	(sed -n '1,2p' requirements-uv.lock; grep -v '^--find-links' requirements-uv.lock.new) > requirements-uv.lock.tmp
	mv requirements-uv.lock.tmp requirements-uv.lock && rm requirements-uv.lock.new

clean:
	rm -rf $(VENV) $(VENV)-tools .pytest_cache .hypothesis site
