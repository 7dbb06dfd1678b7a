# The README's two commands: `make demo` (main job on the built-in simulator) and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test test-tools bench clean real-logs

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $@

demo: $(BIN)/.installed
	$(BIN)/companion demo

# Two workers (pytest-xdist), one a core: many tests wait on a simulator, a socket or a
# subprocess, so the suite takes about 8 minutes here instead of 14 (`pytest -q` runs it serially)
test: $(BIN)/.installed test-tools
	PATH="$$PATH:/usr/sbin" $(BIN)/python -m pytest -q -n 2 --dist worksteal

# What the tests run for real besides Python: mosquitto (the MQTT tests' broker), Debian's
# chromium and its driver (the browser tests; nothing is fetched at test time). Installed with
# apt-get when we are root and they are missing; otherwise one line says what to install.
TEST_TOOLS_MISSING = $$( { command -v mosquitto >/dev/null 2>&1 || [ -x /usr/sbin/mosquitto ] || echo mosquitto; } ; \
	  [ -x /usr/bin/chromium ] || echo chromium; [ -x /usr/bin/chromedriver ] || echo chromium-driver )
test-tools:
	@missing="$(TEST_TOOLS_MISSING)"; missing=$$(echo $$missing); \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    echo "make test: installing $$missing (what the tests run for real)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null; \
	  else \
	    echo "make test: missing $$missing: install it (sudo apt-get install $$missing)" >&2; exit 1; \
	  fi; \
	fi

bench: $(BIN)/.installed
	$(BIN)/python benchmarks/run.py

clean:
	rm -rf $(VENV) .pytest_cache

# companion replay over the shared corpus of real logs (issue 13): benchmarks/real_logs_results.md
REAL_LOGS ?= ../shared/real-logs
real-logs: $(BIN)/.installed
	$(BIN)/python benchmarks/real_logs.py $(REAL_LOGS) --out benchmarks/real_logs_results.md
