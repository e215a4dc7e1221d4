SHELL=/bin/bash
LINT_PATHS=sb3_modap/ tests/ benchmarks/

export OMP_NUM_THREADS ?= 1

pytest:
	python -m pytest -v --durations=15 tests/

test: pytest

quick:
	python -m pytest -v -m "not slow" --durations=15 tests/

type:
	mypy sb3_modap/

lint:
	ruff check ${LINT_PATHS} --output-format=full

format:
	ruff format ${LINT_PATHS}
	ruff check --select I --fix ${LINT_PATHS}

check-codestyle:
	ruff format --check ${LINT_PATHS}

commit-checks: format type lint

.PHONY: pytest test quick type lint format check-codestyle commit-checks
