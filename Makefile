# ArborSeg: the two commands. Both set up everything they need, idempotently.
#   make demo   replay the bundled recording through the stream graph and print the stats
#   make test   the whole test suite (what CI runs)
#   make test-fast   the quick tier (tests not marked slow), for the edit-test loop
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip --disable-pip-version-check -q
# apt packages the tests need: EGL/Mesa for the headless renderer, chromium for the browser test,
# systemd for `systemd-analyze verify` of the units
APT_TEST := libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 chromium systemd
TORCH := torch==2.13.0
MAVPROXY := MAVProxy==1.8.75
# depthai warns "USB protocol not available" on every import where there is no USB (CI, containers)
export DEPTHAI_LEVEL ?= error

.PHONY: demo test test-fast venv venv-test apt-test clean bench

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --upgrade "pip>=24" "setuptools>=68" wheel

# Core install: refreshed only when pyproject.toml changes.
$(VENV)/.stamp-core: pyproject.toml | $(VENV)/bin/python
	$(PIP) install -e .
	touch $@

$(VENV)/.stamp-test: pyproject.toml $(VENV)/.stamp-core
	$(PIP) install "$(TORCH)"
	$(PIP) install -e ".[dev,train,sim,oakd,foxglove,rosbag]" "$(TORCH)"
	$(PIP) install --no-deps "$(MAVPROXY)"
	touch $@

venv: $(VENV)/.stamp-core
venv-test: $(VENV)/.stamp-test apt-test

apt-test:
	@missing=$$(for p in $(APT_TEST); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "installing apt packages: $$missing"; \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing) >/dev/null \
	      || { echo "apt-get install failed for: $$missing"; exit 1; }; \
	  else \
	    echo "NOTE: not root; these apt packages are missing and the tests that need them will skip: $$missing"; \
	    echo "      install them with: sudo apt-get install $$missing"; \
	  fi; \
	fi

demo: venv
	$(VENV)/bin/arborseg demo

# Three tiers, all always run, each module on one worker so that its fixtures are built once:
# 1. `parallel` (training, export, rendering, pure maths, links that assert no time) on two workers, each
#    worker's torch on one thread so that the two share the cores instead of fighting over them;
# 2. the light tests that wait on links, pace a source or assert a rate (`timed`, or in a module marked neither
#    `parallel` nor `alone`), two at a time: beside one another they leave each other the cores that tier 1
#    would take;
# 3. `alone`: the benchmarks and the graphs timed at full load, one at a time with nothing beside them.
test: venv-test
	@rc=0; failed=""; \
	OMP_NUM_THREADS=1 $(PY) -m pytest -q -m "parallel and not timed and not alone" -n 2 --dist loadgroup \
	  || { rc=$$?; failed="$$failed, 1 (parallel)"; }; \
	$(PY) -m pytest -q -m "not alone and (timed or not parallel)" -n 2 --dist loadgroup \
	  || { rc=$$?; failed="$$failed, 2 (light)"; }; \
	$(PY) -m pytest -q -m alone || { rc=$$?; failed="$$failed, 3 (alone)"; }; \
	if [ -n "$$failed" ]; then echo "make test: FAILED in tier(s) $${failed#, }; each summary is above"; \
	else echo "make test: all three tiers passed"; fi; \
	exit $$rc

test-fast: venv-test
	$(PY) -m pytest -q -m "not slow"

bench: venv
	$(VENV)/bin/arborseg bench pipeline

clean:
	rm -rf $(VENV) out .pytest_cache
