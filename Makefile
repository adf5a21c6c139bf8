# Two entry points for a new user (see README): `make run` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin

.PHONY: setup run test bench clean

$(BIN)/liftmon: pyproject.toml setup.py
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $@

setup: $(BIN)/liftmon

# The main job: the service on the embedded default (SQLite, in-process workers) with a demo fleet
# (some installations with misaligned rail joints) uploaded through its HTTP API. Ctrl-C stops it.
run: setup
	$(BIN)/liftmon warmup
	$(BIN)/liftmon serve --demo

# lint and import order first ([tool.ruff] in pyproject.toml), then static types ([tool.mypy]), then the suite
test: setup
	$(BIN)/ruff check liftcore app tests benchmarks docs
	$(BIN)/mypy
	OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest -q

bench: setup
	OPENBLAS_NUM_THREADS=1 $(BIN)/python benchmarks/run.py

clean:
	rm -rf $(VENV) .pytest_cache data
