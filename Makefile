# Two commands matter (see README):
#   make case-study   set up a fresh machine and run the bottleneck case study on its defaults
#   make test         set up a fresh machine and run the whole test suite (notebooks included)
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
OUT    ?= results/case_study
TORCH  ?= torch==2.13.0

.PHONY: setup case-study test lint bench clean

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
	$(BIN)/python -m pytest -q

bench: setup
	$(BIN)/pip install -q -e ".[bench]"
	$(BIN)/python benchmarks/bench_planning.py

clean:
	rm -rf $(VENV) results .pytest_cache
