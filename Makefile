# The README's two commands: `make demo` (install everything, run the pipeline on the smoke
# profile, then the shipped reference escaping the bug trap) and `make test` (the test suite).
# `.ci/run` calls `make test`.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: install demo lint test bench clean

$(BIN)/dishctl: pyproject.toml constraints.txt
	$(PY) -m venv $(VENV)
	# torch first, pinned to the CPU build on disk, so the open range in pyproject.toml
	# never pulls a CUDA build of several GB.
	$(BIN)/pip install -q -c constraints.txt torch==2.13.0
	# the ray extra (~30-40 s, 240 MB) so CI runs the Ray sampler's tests instead of skipping them
	$(BIN)/pip install -q -c constraints.txt -e '.[dev,ray]'
	touch $(BIN)/dishctl

install: $(BIN)/dishctl

# the whole loop in minutes (smoke-sized: its walker is too young to escape the trap), then one bug-trap episode of
# the shipped DISH+ policy and model under the scratch run `demo` (artifacts/reference is only read)
demo: install
	$(BIN)/dishctl pipeline --config configs/smoke.yaml --run smoke
	$(BIN)/dishctl demo

# ruff (lint) over the library, the stages, the benchmarks, the tools and the tests; mypy over the modules listed in pyproject.toml
lint: install
	$(BIN)/ruff check dishctl stages benchmarks tests tools
	$(BIN)/mypy

test: install lint
	$(BIN)/python -m pytest -q

# the product benchmarks, one table of ratios with the load average (benchmarks/run.py; ~10 min on 2 cores)
bench: install
	$(BIN)/python -m benchmarks.run

clean:
	rm -rf $(VENV) build *.egg-info
