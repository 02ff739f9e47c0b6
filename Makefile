# A fresh machine:  `make setup`, `make run`;  `make test` (everything, as CI), `make test-fast` (under a minute).
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
HOST   ?= 127.0.0.1
PORT   ?= 8000
DATA   ?= ./cairn-data

.PHONY: setup run test test-fast clean

$(BIN)/cairn: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $@

setup: $(BIN)/cairn

run: setup
	$(BIN)/cairn serve --host $(HOST) --port $(PORT) --data-dir $(DATA)

# one process per core; a module's tests share a process (its servers start once)
test: setup
	$(BIN)/python -m pytest -q -n auto --dist loadscope

test-fast: setup
	$(BIN)/python -m pytest -q -m "not slow"

clean:
	rm -rf $(VENV) build *.egg-info
