# vsplan -- every target creates the virtual environment itself.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv test lint reproduce-figures regression update-golden clean

$(STAMP): pyproject.toml
	@command -v $(PY) >/dev/null 2>&1 || { echo "error: $(PY) not found (vsplan needs Python 3.11)"; exit 2; }
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	@touch $(STAMP)

venv: $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check vsplan tests experiments

# pytest exit code 5 (no tests collected) is a failure here, like any non-zero code.
test: $(STAMP)
	$(BIN)/ruff check vsplan tests experiments
	$(BIN)/pytest -q

# Golden-log regression only (configs/ci cases vs tests/golden/; also part of `make test`).
regression: $(STAMP)
	$(BIN)/pytest -q tests/test_regression.py

# Rewrite tests/golden/ from the current code, on purpose; review `git diff tests/golden` before committing.
update-golden: $(STAMP)
	VSPLAN_UPDATE_GOLDEN=1 $(BIN)/pytest -q tests/test_regression.py

# Every configs/paper case through calibrate -> plan -> servo -> analyze; figures/ + figures/summary.md.
reproduce-figures: $(STAMP)
	$(BIN)/python experiments/reproduce_figures.py --configs configs/paper --runs runs/paper --figures figures

clean:
	rm -rf $(VENV) build *.egg-info
