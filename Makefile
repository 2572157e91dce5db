# Two commands on a fresh machine: `make demo` and `make test`.
# Every target installs what it needs into .venv first; `install` is a no-op
# when .venv is newer than pyproject.toml.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: install test fuzz demo bench soak lint clean

install: $(STAMP)

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "cdpr-gateway needs Python 3.11 or newer; set PYTHON=...")'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

# Two workers, whole files each (a file's servers and fixtures stay on one worker;
# tests/tools/addresses.py gives each worker its own loopback addresses).
test: install
	$(BIN)/python -m pytest -n 2 --dist loadfile

fuzz: install
	CDPR_FUZZ_RANDOM=1 $(BIN)/python -m pytest tests/fuzz tests/gateway/detector

demo: install
	$(BIN)/cdpr-gateway demo

bench: install
	$(BIN)/python -m benchmarks

# 1 h at 100 Hz (CDPR_SOAK_S=600 for 10 min); not part of `make test` (its 2-min version is).
soak: install
	$(BIN)/python -m benchmarks.soak

lint: install
	$(BIN)/ruff check gateway plc_mock tests benchmarks

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
