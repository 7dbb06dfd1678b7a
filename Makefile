# The README's two commands: `make demo` (main job on the built-in simulator) and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test test-tools bench clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $@

demo: $(BIN)/.installed
	$(BIN)/companion demo

test: $(BIN)/.installed test-tools
	PATH="$$PATH:/usr/sbin" $(BIN)/python -m pytest -q

# What the tests run for real besides Python: mosquitto (the MQTT tests' broker). Installed with
# apt-get when we are root and it is missing; otherwise one line says what to install.
test-tools:
	@if ! command -v mosquitto >/dev/null 2>&1 && [ ! -x /usr/sbin/mosquitto ]; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    echo "make test: installing mosquitto (the MQTT tests' broker)"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mosquitto >/dev/null; \
	  else \
	    echo "make test: mosquitto is missing: install it (sudo apt-get install mosquitto)" >&2; exit 1; \
	  fi; \
	fi

bench: $(BIN)/.installed
	$(BIN)/python benchmarks/run.py

clean:
	rm -rf $(VENV) .pytest_cache
