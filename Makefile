# Every target builds its own virtual environment first, so a fresh clone needs nothing else.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# Compiled programs are cached where `import ppt` puts them for every entry point, tests included
# (ppt/__init__.py): JAX_COMPILATION_CACHE_DIR if set, else $XDG_CACHE_HOME/ppt/jax (~/.cache/ppt/jax),
# which make clean removes (a folder of the user's own choosing it leaves alone).
PPT_CACHE := $(or $(XDG_CACHE_HOME),$(HOME)/.cache)/ppt/jax
export PYTHONUNBUFFERED := 1
# glibc's malloc settings for XLA's CPU runtime are applied by `import ppt` itself (ppt/allocator.py).

.PHONY: venv test smoke lint format train-multistep train-onestep sweep pretrain-vae range-search sensitivity bench-sim bench-train plot-throws results mutation clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

# --dist loadgroup: tests that share a session fixture (an xdist_group mark) run on one worker.
# The tests compile hundreds of small programs, many of them again in another worker or a child
# process: caching every compile, not only those over a second, saves roughly half a minute cold (docs/testing.md).
TEST_CACHE := JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0
test: venv
	$(TEST_CACHE) $(BIN)/python -m pytest -n 2 --dist loadgroup -m "not smoke" --durations=15 tests

# Every experiments/ script on a tiny setting (tests/test_experiments.py, tests/test_notebook.py), the slower
# clips and the slowest integration tests (a smoke mark each): their compiles take minutes, so make test leaves them out.
smoke: venv
	$(TEST_CACHE) $(BIN)/python -m pytest -n 2 -m smoke --durations=0 tests

lint: venv
	$(BIN)/ruff check ppt experiments tests tools
	$(BIN)/ruff format --check ppt experiments tests tools

format: venv
	$(BIN)/ruff format ppt experiments tests tools
	$(BIN)/ruff check --fix ppt experiments tests tools

# ARGS passes options and overrides through to every command, e.g. make train-onestep ARGS="history=0 seed=3"
train-multistep: venv
	$(BIN)/python -m ppt.train --setting multistep $(ARGS)

train-onestep: venv
	$(BIN)/python -m ppt.train --setting onestep $(ARGS)

sweep: venv
	$(BIN)/python experiments/sweep.py $(ARGS)

range-search: venv
	$(BIN)/python experiments/range_search.py $(ARGS)

sensitivity: venv
	$(BIN)/python experiments/sensitivity.py $(ARGS)

bench-train: venv
	$(BIN)/python experiments/bench_train.py $(ARGS)

bench-sim: venv
	$(BIN)/python experiments/bench_sim.py $(ARGS)

plot-throws: venv
	$(BIN)/python experiments/plot_throws.py $(ARGS)

pretrain-vae: venv
	$(BIN)/python experiments/pretrain_vae.py $(ARGS)

# Several training seeds on several sets of unseen planes, beside the best launch, e.g.
# make results ARGS="--name onestep_n5 --setting onestep history=5 --json runs/onestep_n5.json"
results: venv
	$(BIN)/python experiments/results.py $(ARGS)

# Hours on two cores (the learner alone: 1 h 47 min with ARGS="--modules learner --workers 2"); not part of make test. Survivors: docs/testing.md.
mutation: venv
	$(BIN)/pip install --quiet -e '.[dev,mutation]'
	$(BIN)/python tools/mutation.py $(ARGS)

clean:
	rm -rf $(VENV) .cache .pytest_cache .ruff_cache "$(PPT_CACHE)"
	$(if $(JAX_COMPILATION_CACHE_DIR),@echo "left JAX_COMPILATION_CACHE_DIR=$(JAX_COMPILATION_CACHE_DIR) as it is")
