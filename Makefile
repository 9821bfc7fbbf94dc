# volsurf — one command sets up and builds a dataset, one runs the tests.
#   make dataset [DOMAIN=primitives] [OUT=data] [ARGS="--set ingest.count=50"]
#   make test
PYTHON ?= python3
VENV   ?= .venv
DOMAIN ?= primitives
OUT    ?= data
ARGS   ?=
FIXTURES ?= build/fixtures
BIN    := $(VENV)/bin

.PHONY: setup dataset test fixtures bench clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@

setup: $(BIN)/.installed

dataset: setup
	$(BIN)/volsurf run --domain $(DOMAIN) --out $(OUT) $(ARGS)
	$(BIN)/volsurf status --domain $(DOMAIN) --out $(OUT) $(ARGS)

test: setup
	$(BIN)/python -m pytest

fixtures: setup
	rm -rf $(FIXTURES)
	$(BIN)/volsurf run --domain primitives --out $(FIXTURES) --quiet --set ingest.count=7
	$(BIN)/volsurf validate --domain primitives --out $(FIXTURES)

bench: setup
	@for b in bench/*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean:
	rm -rf build $(OUT)
