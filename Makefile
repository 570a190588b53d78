# `make demo` and `make test` create or reuse .venv, install ogpo into it, then run.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# The CPU wheel of torch is pinned first so no dependency pulls a CUDA build on CPU machines;
# set TORCH_SPEC= (empty) to keep a torch you installed yourself.
TORCH_SPEC ?= torch==2.13.0
# robosuite without its mink pin (numpy<2); pyproject.toml lists the dependencies it needs.
ROBOSUITE_SPEC ?= robosuite==1.5.2

.PHONY: install demo test bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(VENV)/.installed: $(BIN)/python pyproject.toml
	@if [ -n "$(TORCH_SPEC)" ]; then $(BIN)/pip install -q "$(TORCH_SPEC)"; fi
	$(BIN)/pip install -q -e ".[test,sweep,track,video]"
	$(BIN)/pip install -q --no-deps $(ROBOSUITE_SPEC)
	touch $@

install: $(VENV)/.installed

demo: install
	$(BIN)/ogpo demo

test: install
	$(BIN)/python -m pytest -q -x -n auto --dist loadfile --durations=15 tests

bench: install
	$(BIN)/python benchmarks/update_throughput.py

clean:
	rm -rf $(VENV) runs
