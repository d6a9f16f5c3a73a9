# Two entry points for newcomers: `make demo` and `make test`. Each creates .venv first.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin

$(BIN)/clvit: pyproject.toml
	@command -v $(PY) >/dev/null || { echo "error: $(PY) not found (clvit needs Python 3.11)"; exit 2; }
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $(BIN)/clvit

venv: $(BIN)/clvit

demo: venv
	$(BIN)/clvit demo --out demo-out

# The review app's browser tests drive Debian's Chromium (never a downloaded browser).
browser:
	bash .ci/install-browser.sh

# Everything: the tests in tests/ and the docstring examples in clvit/ (see pyproject.toml).
test: venv browser
	$(BIN)/python -m pytest -q

# No browser, no torchrun, nothing slow: the quick loop while working.
test-fast: venv
	$(BIN)/python -m pytest -q -m "not browser and not slow and not distributed"

# The fuzz tests with many more examples (`make test` runs them with a few).
fuzz: venv
	HYPOTHESIS_PROFILE=long $(BIN)/python -m pytest -q -m fuzz

# mypy starts with the modules that have clear types; $(wildcard) keeps the paths that exist, so the
# list can name modules before they land (clvit/train.py becomes clvit/train/).
MYPY_PATHS := $(wildcard clvit/models clvit/lines.py clvit/train clvit/navigation.py)

# All three checks run, so one report shows every finding; the target fails if any of them did.
lint: venv
	@status=0; \
	echo "ruff check ."; $(BIN)/ruff check . || status=1; \
	echo "ruff format --check ."; $(BIN)/ruff format --check . || status=1; \
	echo "mypy $(MYPY_PATHS)"; $(BIN)/mypy $(MYPY_PATHS) || status=1; \
	exit $$status

# The documentation site (docs/, mkdocs.yml) at http://127.0.0.1:8000.
docs: venv
	$(BIN)/pip install -q -e '.[docs]'
	$(BIN)/mkdocs serve

.PHONY: venv browser demo test test-fast fuzz lint docs
