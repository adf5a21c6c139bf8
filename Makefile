# Two entry points for a new user (see README): `make run` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin

.PHONY: setup run test bench clean

$(BIN)/liftmon: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $@

setup: $(BIN)/liftmon

# The main job: simulate a demo trip on the test bench (with a misaligned rail joint) and summarise it.
run: setup
	$(BIN)/liftmon warmup
	$(BIN)/liftmon simulate --preset test-bench --from-height 0.4 --to-height 2.1 --load 10 \
	    --fault joint:1.25:1.0 --seed 1 -o demo-trip.parquet

test: setup
	OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest -q

bench: setup
	OPENBLAS_NUM_THREADS=1 $(BIN)/python benchmarks/run.py

clean:
	rm -rf $(VENV) .pytest_cache demo-trip.parquet
