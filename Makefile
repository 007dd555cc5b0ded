# rig: two commands. `make demo` runs the main job on the simulated rig; `make test` runs the test suite.
# Both run `make setup` first, which is idempotent and safe to repeat.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.stamp-setup

.PHONY: setup demo test lint clean system-deps fidelity

setup: system-deps $(STAMP)

# open3d needs libusb-1.0 at import time. Install it with apt when it is missing and apt is usable,
# otherwise say exactly what to run.
system-deps:
	@if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
		:; \
	elif command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
		echo "setup: installing the system library libusb-1.0-0 (needed by open3d)"; \
		(apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0) >/dev/null \
			|| { echo "setup: apt-get failed; run: sudo apt-get install -y libusb-1.0-0" >&2; exit 1; }; \
	elif command -v apt-get >/dev/null 2>&1 && command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then \
		echo "setup: installing the system library libusb-1.0-0 (needed by open3d)"; \
		(sudo apt-get update -qq && sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0) >/dev/null; \
	else \
		echo "setup: the system library libusb-1.0 is missing (open3d needs it). Install it, then rerun make:" >&2; \
		echo "    sudo apt-get install -y libusb-1.0-0        # Debian/Ubuntu" >&2; \
		echo "    sudo dnf install -y libusb1                  # Fedora/RHEL" >&2; \
		exit 1; \
	fi

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else 1)' || \
		{ echo "setup: rig needs Python 3.11 (found $$($(PYTHON) --version 2>&1)); run: make PYTHON=python3.11" >&2; exit 1; }
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,netft,phoxi,panda,fr3]'
	@touch $(STAMP)
	@echo "setup: .venv is ready (activate with: source $(BIN)/activate)"

demo: setup
	$(BIN)/python -m rig.demo

test: setup
	$(BIN)/python -m pytest -m "not fidelity"

fidelity: setup
	$(BIN)/python -m pytest -m fidelity

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
