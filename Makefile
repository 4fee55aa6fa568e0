# Two commands on a fresh machine: `make demo` and `make test`. Both build .venv when missing.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# small matrices everywhere: BLAS threads only contend (see kns_service/cli.py)
export OPENBLAS_NUM_THREADS ?= 1

.PHONY: demo test bench sitl clean venv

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
	$(PY) -m pytest -n 2 --dist loadgroup -q --durations=15

# ArduCopter SITL (../shared/sitl) beside kns run, in a private network namespace: the box
# flight of issue 17 with a 60 s GNSS outage, for EKF3 alone, on KNS's ODOMETRY and on its
# GPS_INPUT; the table as JSON on stdout and in $(SITL_OUT)/result.json (about 20 min).
# Skipped, saying why, without the binary or unshare --net. SITL_VARIANT=odometry: one.
SITL_OUT ?= build/sitl
SITL_VARIANT ?= all
sitl: $(STAMP)
	$(PY) -m sim_link.sitl --out $(SITL_OUT) --variant $(SITL_VARIANT)

# every benchmark (each prints one JSON object), or some: make bench BENCHES=benchmarks/bench_pipeline.py
BENCHES ?= $(wildcard benchmarks/bench_*.py)
bench: $(STAMP)
	@for b in $(BENCHES); do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis build *.egg-info
