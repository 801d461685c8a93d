# Two entry points (see README): `make demo` and `make test`. Both set up .venv first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: setup demo test bench docs lint clean

$(BIN)/activate:
	$(PY) -m venv $(VENV)

# torch==2.13.0 first: a bare `torch` requirement would pull a multi-GB CUDA build. The
# install compiles the fused kernels against it (setup.py; a few minutes): no build isolation,
# which would fetch a fresh torch. `.[dev]` includes every extra (io, cli, splats).
$(VENV)/.installed: pyproject.toml setup.py | $(BIN)/activate
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0 'setuptools>=77'
	$(BIN)/pip install -q --no-build-isolation -e '.[dev]'
	touch $@

setup: $(VENV)/.installed

demo: setup
	$(BIN)/torch-sh demo --overwrite

test: setup
	$(BIN)/python -m pytest -q

bench: setup
	$(BIN)/pip install -q --no-build-isolation -e '.[bench]'
	$(BIN)/torch-sh bench --overwrite

# The documentation site → docs/_build/html (warnings are errors). Installs the `docs`
# extra's packages alone: reinstalling the project would rebuild it.
DOCS_DEPS = $(BIN)/python -c "import tomllib; print(' '.join(tomllib.load(open('pyproject.toml', \
	'rb'))['project']['optional-dependencies']['docs']))"
docs: setup
	$(BIN)/pip install -q $$($(DOCS_DEPS))
	$(BIN)/python -m sphinx -W --keep-going -q -b html docs docs/_build/html

lint: setup
	$(BIN)/ruff check torch_sh tests benchmarks examples

clean:
	rm -rf $(VENV) out
