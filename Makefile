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

test: venv browser
	$(BIN)/python -m pytest -q

# The fuzz suite's long profile (tests/test_fuzz.py; `make test` runs its fast one).
fuzz: venv
	CLVIT_FUZZ=long $(BIN)/python -m pytest -q tests/test_fuzz.py

.PHONY: venv browser demo test fuzz
