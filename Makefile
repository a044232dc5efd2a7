# `make demo` and `make test` set everything up on first use.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# torch first, pinned, so pip takes the local CPU wheel and never a CUDA build
	$(BIN)/python -m pip install --quiet "torch==2.13.0"
	$(BIN)/python -m pip install --quiet -e ".[dev,plots,rl,flight,distributed,marl]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/ceda demo

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest
	# the float-sensitive tests again on torch's scalar and NumPy's baseline kernels
	$(BIN)/python -m tests.kernel_paths

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_env.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis
