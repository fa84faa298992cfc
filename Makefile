# tetherocp — every target creates .venv and installs the package on first use.
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
CLI     = $(VENV)/bin/tetherocp
STAMP   = $(VENV)/.installed-$(shell $(PYTHON) -c "import hashlib;print(hashlib.sha1(open('pyproject.toml','rb').read()).hexdigest()[:12])")
# One BLAS thread: the solvers' dense algebra is small, and two threads on two cores
# fight with the rest of the run.
export OPENBLAS_NUM_THREADS ?= 1

# Reference orbits shipped in solutions/, one per problem file of the same stem.
SOLUTIONS = dumbbell_i45_eps1.5 dumbbell_i25_eps1.2_var flexible_n8_fig9 flexible_n8_case4 \
            flexible_n8_case1

# Test processes (pytest-xdist): files are shared out whole, so a module's fixtures are
# built once; the workers share one kernel cache.
TEST_WORKERS ?= 2
PYTEST = $(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile
# glibc >= 2.33: libm's non-FMA code paths, as on a processor without FMA and AVX2.
OTHER_LIBM = glibc.cpu.hwcaps=-AVX2,-FMA,-AVX

.PHONY: install test test-fast test-portable lint demo solutions reproduce reproduce-quick bench docs clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test,sweep]"
	rm -f $(VENV)/.installed-* && touch $(STAMP)

install: $(STAMP)

## lint: ruff over the package, tests, benchmarks and the documentation's Python
lint: $(STAMP)
	$(VENV)/bin/ruff check $(wildcard tetherocp tests benchmarks docs)

## test: lint, then the whole test suite (what CI runs; about 3 minutes on 2 cores)
test: lint
	$(PYTEST)

## test-fast: lint, then every test not marked slow (under a minute)
test-fast: lint
	$(PYTEST) -m "not slow"

## test-portable: the comparisons across machines and back ends (tests marked contract)
## once more with glibc's other libm code paths, as on another processor
test-portable: $(STAMP)
	@$(PY) tests/libm_probe.py
	GLIBC_TUNABLES=$(OTHER_LIBM) $(PYTEST) -m contract

## demo: the main job on the built-in default problem; results under out/
demo: $(STAMP)
	$(CLI) demo --out out

## solutions: regenerate the reference orbits in solutions/ from problems/
solutions: $(STAMP)
	@for s in $(SOLUTIONS); do \
	  $(CLI) periodic problems/$$s.toml -o solutions/$$s.h5 || exit 1; \
	done
	$(CLI) optimize problems/optimize_dumbbell_fig8.toml -o solutions/optimal_dumbbell_fig8.h5

## reproduce: every experiment of the paper; writes report/ (about half an hour)
reproduce: $(STAMP)
	$(PY) -m tetherocp.paper --out report

## reproduce-quick: the same with one orbit per run (minutes)
reproduce-quick: $(STAMP)
	$(PY) -m tetherocp.paper --quick --out out/report-quick

## bench: benchmark scripts, each printing figures beside a peer's
bench: $(STAMP)
	$(PY) -m pip install --quiet -e ".[test,sweep,bench]"
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

## docs: the documentation site in docs/_build/html, built offline from scratch with
## warnings as errors (the example gallery runs); then its links and images are checked
## (tests/test_docs_site.py) and, where chromium is installed, two pages are screenshot
DOCS_HTML  = docs/_build/html
DOCS_STAMP = $(VENV)/.docs-$(notdir $(STAMP))
$(DOCS_STAMP): $(STAMP)
	$(PY) -m pip install --quiet -e ".[test,sweep,docs]"
	rm -f $(VENV)/.docs-* && touch $(DOCS_STAMP)

docs: $(DOCS_STAMP)
	rm -rf docs/_build docs/auto_examples
	MPLBACKEND=Agg $(VENV)/bin/sphinx-build -W --keep-going -q -b html docs $(DOCS_HTML)
	$(PY) docs/screenshots.py $(DOCS_HTML)
	TETHEROCP_DOCS_SITE=$(DOCS_HTML) $(PY) -m pytest -q -p no:cacheprovider tests/test_docs_site.py

clean:
	rm -rf out build .pytest_cache .ruff_cache docs/_build docs/auto_examples
