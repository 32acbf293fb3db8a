# Two commands matter (see README):
#   make case-study   set up a fresh machine and run the bottleneck case study on its defaults
#   make test         set up a fresh machine and run the whole test suite (notebooks included)
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
OUT    ?= results/case_study
TORCH  ?= torch==2.13.0
# pytest processes (pytest-xdist; a test file stays in one process, so its module fixtures
# are built once); 1 runs the suite in this process
JOBS   ?= 2
PYTEST := $(BIN)/python -m pytest -q $(if $(filter 1,$(JOBS)),,-n $(JOBS) --dist loadfile)

.PHONY: setup case-study test test-other-cpu lint bench clean

$(BIN)/activate:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

setup: $(BIN)/activate
	# the pinned CPU build of torch first, so the package's torch range installs nothing more
	$(BIN)/pip install -q $(TORCH)
	$(BIN)/pip install -q -e ".[all]"

case-study: setup
	# --force: a repeat run replaces the outputs of the last one in $(OUT)
	$(BIN)/ergodic-dso case-study --out $(OUT) --force

test: setup
	$(BIN)/ruff check ergodic_dso kernels tests experiments benchmarks notebooks
	$(PYTEST)

# the solver, problem and strategy tests again on another CPU's rounding (no AVX-512 or AVX2
# kernels in torch, AVX2 in MKL, OpenBLAS's kernels of an SSE3 core): a test tied to one
# machine's iterates fails here
test-other-cpu: setup
	ATEN_CPU_CAPABILITY=default MKL_ENABLE_INSTRUCTIONS=AVX2 OPENBLAS_CORETYPE=Prescott \
		$(PYTEST) tests/solvers tests/problem tests/navigation

bench: setup
	$(BIN)/pip install -q -e ".[bench]"
	$(BIN)/python benchmarks/bench_planning.py

clean:
	rm -rf $(VENV) results .pytest_cache
