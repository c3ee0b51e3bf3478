# vsplan -- every target creates the virtual environment itself.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

# constraints.txt: the exact versions the goldens (tests/golden/) and the README's numbers were made with.
# Every target below installs through it; `pip install vsplan` alone uses pyproject's ranges instead.
LOCK := constraints.txt
LOCK_VENV := .venv-lock

.PHONY: venv test lint docs reproduce-figures regression update-golden lock clean

$(STAMP): pyproject.toml $(LOCK)
	@command -v $(PY) >/dev/null 2>&1 || { echo "error: $(PY) not found (vsplan needs Python 3.11)"; exit 2; }
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade -c $(LOCK) pip
	$(BIN)/pip install --quiet -c $(LOCK) -e '.[dev]'
	@touch $(STAMP)

venv: $(STAMP)

# The linter and the formatter (ruff format --check: the tree is formatted by `ruff format vsplan tests experiments`).
lint: $(STAMP)
	$(BIN)/ruff check vsplan tests experiments examples
	$(BIN)/ruff format --check vsplan tests experiments examples

# The documentation site (docs/_build/html/index.html): Sphinx with numpydoc and myst-parser, the API pages
# generated from the docstrings, warnings as errors; then the doctest builder runs the tutorial's code
# (docs/tutorial.md) on the same doctrees.
DOCS_BUILD := docs/_build
docs: $(STAMP)
	rm -rf $(DOCS_BUILD) docs/api
	$(BIN)/sphinx-build -W --keep-going -q -b html -d $(DOCS_BUILD)/doctrees docs $(DOCS_BUILD)/html
	$(BIN)/sphinx-build -W --keep-going -q -b doctest -d $(DOCS_BUILD)/doctrees docs $(DOCS_BUILD)/doctest

# pytest exit code 5 (no tests collected) is a failure here, like any non-zero code.
test: $(STAMP)
	$(BIN)/ruff check vsplan tests experiments examples
	$(BIN)/ruff format --check vsplan tests experiments examples
	$(BIN)/pytest -q

# Golden-log regression only (configs/ci cases vs tests/golden/; also part of `make test`).
regression: $(STAMP)
	$(BIN)/pytest -q tests/test_regression.py

# Rewrite tests/golden/ from the current code, on purpose; review `git diff tests/golden` before committing.
update-golden: $(STAMP)
	VSPLAN_UPDATE_GOLDEN=1 $(BIN)/pytest -q tests/test_regression.py

# Every configs/paper case through calibrate -> plan -> servo -> analyze; figures/ + figures/summary.md;
# then the arm cases of configs/robots into figures/robots/ (with the joints against their limits); their tables
# go to docs/results.md's sections and the README's headline table (experiments/results_doc.py).
reproduce-figures: $(STAMP)
	$(BIN)/python experiments/reproduce_figures.py --configs configs/paper --runs runs/paper --figures figures
	$(BIN)/python experiments/reproduce_figures.py --configs configs/robots --runs runs/robots --figures figures/robots
	$(BIN)/python experiments/results_doc.py --section paper --file figures/summary.md
	$(BIN)/python experiments/results_doc.py --section robots --file figures/robots/summary.md
	$(BIN)/python experiments/results_doc.py --headline

# Re-resolve the newest versions pyproject's ranges allow in a scratch venv and write them to constraints.txt.
# Then `make venv` installs them; run `make update-golden` and review the diff if results moved.
lock:
	@command -v $(PY) >/dev/null 2>&1 || { echo "error: $(PY) not found (vsplan needs Python 3.11)"; exit 2; }
	rm -rf $(LOCK_VENV)
	$(PY) -m venv $(LOCK_VENV)
	$(LOCK_VENV)/bin/pip install --quiet --upgrade pip
	$(LOCK_VENV)/bin/pip install --quiet -e '.[dev]'
	{ echo "# Exact versions for make venv/test/reproduce-figures (pip install -c $(LOCK)); refreshed by make lock."; \
	  $(LOCK_VENV)/bin/pip freeze --all --exclude-editable --exclude vsplan --exclude setuptools --exclude wheel; } > $(LOCK).tmp
	mv $(LOCK).tmp $(LOCK)
	rm -rf $(LOCK_VENV)

clean:
	rm -rf $(VENV) $(LOCK_VENV) build *.egg-info docs/_build docs/api
