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

.PHONY: venv browser demo test

# Mutation testing of the core modules (tools/mutate.py lists them with their fast tests): one
# module at a time, one worker, minutes per module. `make mutate MODULES=clvit/metrics.py` for one.
mutate: venv
	$(BIN)/python -c "import mutmut" 2>/dev/null || $(BIN)/pip install -q -e '.[test,mutate]'
	$(BIN)/python tools/mutate.py $(MODULES)

.PHONY: mutate
