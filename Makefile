# tetherocp — every target creates .venv and installs the package on first use.
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
STAMP   = $(VENV)/.installed-$(shell $(PYTHON) -c "import hashlib,sys;print(hashlib.sha1(open('pyproject.toml','rb').read()).hexdigest()[:12])")

.PHONY: install test lint demo solutions reproduce bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test]"
	rm -f $(VENV)/.installed-* && touch $(STAMP)

install: $(STAMP)

## lint: ruff over the package, tests and benchmarks
lint: $(STAMP)
	$(VENV)/bin/ruff check $(wildcard tetherocp tests benchmarks)

## test: lint, then the whole test suite
test: lint
	$(PY) -m pytest -q

## demo: the main job on the built-in default problem; results under out/
demo: $(STAMP)
	$(VENV)/bin/tetherocp demo --out out

clean:
	rm -rf out build .pytest_cache .ruff_cache
