# Two commands on a fresh machine: `make demo` and `make test`. Both build .venv when missing.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# small matrices everywhere: BLAS threads only contend (see kns_service/cli.py)
export OPENBLAS_NUM_THREADS ?= 1

.PHONY: demo test bench clean venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/kns demo

# loadgroup: the tests marked xdist_group("loopback-demo-ports") share one worker (kns demo
# listens on the fixed ports of config/loopback*.toml; tests/packaging builds its venv once)
test: $(STAMP)
	$(PY) -m pytest -n 2 --dist loadgroup -q

# every benchmark (each prints one JSON object), or some: make bench BENCHES=benchmarks/bench_pipeline.py
BENCHES ?= $(wildcard benchmarks/bench_*.py)
bench: $(STAMP)
	@for b in $(BENCHES); do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis build *.egg-info
