# tomgs: `make demo` runs the whole pipeline on the bundled sample, `make test` runs the tests.
# Both create the virtual environment (.venv) and install the project when it is missing.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.tomgs-installed
SAMPLE ?= samples/room_smooth
DEMO_WS ?= ws/demo

.PHONY: setup demo test bench clean-demo

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[dev]"
	@touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/tomgs run $(SAMPLE) $(DEMO_WS)

test: $(STAMP)
	$(BIN)/python -m pytest -n 2 -p no:cacheprovider tests

bench: $(STAMP)
	for b in bench/*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean-demo:
	rm -rf $(DEMO_WS)
