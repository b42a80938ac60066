# needleplan: set-up, demo and tests. Needs Python 3.11+ and make.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/needleplan demo --out demo-output

test: $(STAMP)
	$(BIN)/ruff check src tests benchmarks examples
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	cd benchmarks && ../$(BIN)/python bench_cli_startup.py
	cd benchmarks && ../$(BIN)/python bench_insertion_paper.py
	cd benchmarks && ../$(BIN)/python bench_insertion_default.py
	cd benchmarks && ../$(BIN)/python bench_insertion_5k.py
	cd benchmarks && ../$(BIN)/python bench_reproduce.py
	cd benchmarks && ../$(BIN)/python bench_scaling.py

clean:
	rm -rf $(VENV) demo-output .pytest_cache
