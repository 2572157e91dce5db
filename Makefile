# Two commands on a fresh machine: `make demo` and `make test`.
# Every target installs what it needs into .venv first; `install` is a no-op
# when .venv is newer than pyproject.toml.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: install node-clients test test-quick fuzz demo bench soak lint clean

install: $(STAMP)

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "cdpr-gateway needs Python 3.11 or newer; set PYTHON=...")'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

# Independent ADS and OPC-UA clients (npm's ads-client v2 and v1, node-opcua-client)
# that tests drive as black boxes, pinned by tests/node/package-lock.json. Without
# node or npm (or the registry) those tests skip and say why.
NODE_DIR := tests/node
NODE_STAMP := $(NODE_DIR)/node_modules/.installed

node-clients: $(NODE_STAMP)

$(NODE_STAMP): $(NODE_DIR)/package.json $(NODE_DIR)/package-lock.json
	@if command -v npm >/dev/null 2>&1; then \
	  npm ci --prefix $(NODE_DIR) --no-audit --no-fund --loglevel=error && touch $@ \
	  || echo "node-clients: npm ci failed; the interop tests will skip"; \
	else echo "node-clients: npm not found; the interop tests will skip"; fi

# Two workers, whole files each (a file's servers and fixtures stay on one worker;
# tools/addresses.py gives each worker its own loopback addresses). Files are handed
# out in collection order (xdist would sort them by test count), and tests/conftest.py
# puts the real-time files (marker `slow`) first, so a long one never comes last.
test: install node-clients
	$(BIN)/python -m pytest -n 2 --dist loadfile --no-loadscope-reorder

# The same without the real-time files: the quick loop while editing (not what CI runs).
test-quick: install
	$(BIN)/python -m pytest -n 2 --dist loadfile --no-loadscope-reorder -m "not slow"

fuzz: install
	CDPR_FUZZ_RANDOM=1 $(BIN)/python -m pytest tests/fuzz tests/gateway/detector

demo: install
	$(BIN)/cdpr-gateway demo

bench: install
	$(BIN)/python -m benchmarks

# 1 h at 100 Hz (CDPR_SOAK_S=600 for 10 min); not part of `make test` (its 2-min version is).
soak: install
	$(BIN)/python -m benchmarks.soak

# ruff, then mypy on the two packages (settings in pyproject.toml [tool.mypy]).
lint: install
	$(BIN)/ruff check gateway plc_mock tests benchmarks studies tools
	$(BIN)/mypy gateway plc_mock

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache $(NODE_DIR)/node_modules
