# The README's two commands: `make demo` (main job on the built-in simulator) and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test bench clean real-logs

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $@

demo: $(BIN)/.installed
	$(BIN)/companion demo

test: $(BIN)/.installed
	$(BIN)/python -m pytest -q

bench: $(BIN)/.installed
	$(BIN)/python benchmarks/run.py

clean:
	rm -rf $(VENV) .pytest_cache

# companion replay over the shared corpus of real logs (issue 13): benchmarks/real_logs_results.md
REAL_LOGS ?= ../shared/real-logs
real-logs: $(BIN)/.installed
	$(BIN)/python benchmarks/real_logs.py $(REAL_LOGS) --out benchmarks/real_logs_results.md
