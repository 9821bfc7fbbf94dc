# volsurf — one command sets up and builds a dataset, one runs the tests.
#   make dataset [DOMAIN=corals] [OUT=data] [ARGS="--set ingest.count=100"]
#   make test
PYTHON ?= python3
VENV   ?= .venv
DOMAIN ?= corals
OUT    ?= data
ARGS   ?=
FIXTURES ?= build/fixtures
# torch for the features stage and its tests; a CPU build is enough (below 2.14
# this machine's CPU wheel is picked; on a GPU box set TORCH_SPEC=torch)
TORCH_SPEC ?= torch>=2.4,<2.14
BIN    := $(VENV)/bin

.PHONY: setup dataset test lint fixtures bench clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet "$(TORCH_SPEC)"
	$(BIN)/python -m pip install --quiet -e '.[test,features,browser,view,segment,photos,ray,export,draco,s3]'
	# the formats extra (bpy, 370 MB) without its numpy<2 pin; skipped where no wheel fits this Python
	-$(BIN)/python -m pip install --quiet --no-deps 'bpy>=4.2,<5'
	touch $@

setup: $(BIN)/.installed

dataset: setup
	$(BIN)/volsurf run --domain $(DOMAIN) --out $(OUT) $(ARGS)
	$(BIN)/volsurf export --domain $(DOMAIN) --out $(OUT) $(ARGS)
	$(BIN)/volsurf card --domain $(DOMAIN) --out $(OUT) $(ARGS)
	$(BIN)/volsurf status --domain $(DOMAIN) --out $(OUT) $(ARGS)

# lint (ruff check: pyflakes, pycodestyle, imports, bugbear, pyupgrade, ruff, blind excepts; ruff format
# --check; config in pyproject.toml), then the suite
test: setup lint
	$(BIN)/python -m pytest

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# regenerate the tiny fixture dataset, validate it, compare with tests/golden/
# (make fixtures UPDATE=1 rewrites the goldens: review them as a diff)
fixtures: setup
	rm -rf $(FIXTURES)
	$(BIN)/python tests/make_fixtures.py --out $(FIXTURES) $(if $(UPDATE),--update,)

# make bench JSON=1: each writes bench/results/NAME.json, then bench/report.py rewrites docs/benchmarks.md
bench: setup
	@for b in bench/*.py; do [ "$$b" = bench/report.py ] && continue; echo "== $$b"; \
	  $(BIN)/python $$b $(if $(JSON),--json bench/results/$$(basename $$b .py).json,) || exit 1; done
	$(if $(JSON),$(BIN)/python bench/report.py,)

clean:
	rm -rf build $(OUT)
