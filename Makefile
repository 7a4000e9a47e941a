# Two commands on a fresh machine:  make demo  and  make test
# Each creates its own virtual environment; torch 2.13.0 (CPU) is installed
# first and explicitly, since any other torch request pulls a CUDA build.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
DEMO_DIR ?= out/demo

.PHONY: demo test venv system-deps bench clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test]'
	touch $@

venv: $(BIN)/.installed

system-deps:
	bash scripts/system-deps.sh

demo: venv
	$(BIN)/mapstore demo $(DEMO_DIR) --overwrite

# two processes (pytest-xdist): the demo's tests on one, the rest file by file (tests/conftest.py)
test: venv system-deps
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup

bench: venv
	$(BIN)/python bench/store.py

clean:
	rm -rf $(VENV) out
