# quaketag: two commands set up a fresh machine.
#   make demo   create .venv, install quaketag, run the main job end to end
#   make test   create .venv, install with dev extras, lint and run the tests
# Both are idempotent: the venv is reinstalled only when pyproject.toml changes.

PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
DEMO_OUT ?= demo-out
GROUND_MOTIONS ?= ../shared/data/ground_motions

# System libraries openseespy (the simulator's building model) links against; the tests
# also need the headless browser of the dashboard test (tests/service/test_dashboard_browser.py)
# and strace for the power-cut simulation (tests/service/test_faults_storage.py).
SYSTEM_PACKAGES := libblas3 liblapack3
TEST_SYSTEM_PACKAGES := $(SYSTEM_PACKAGES) chromium strace

.PHONY: demo test lint bench system-deps test-system-deps clean

$(VENV)/.installed-runtime: pyproject.toml | system-deps
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[sim]'
	touch $@

$(VENV)/.installed-dev: pyproject.toml | test-system-deps
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $@ $(VENV)/.installed-runtime

# $(call apt_install,PACKAGES): install what is missing (as root), else print the command.
define apt_install
	@missing=""; for p in $(1); do \
	  dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "install ok installed" || missing="$$missing $$p"; \
	done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "installing system packages:$$missing"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	  else \
	    echo "missing system packages:$$missing"; \
	    echo "run: sudo apt-get update && sudo apt-get install -y$$missing"; exit 1; \
	  fi; \
	fi
endef

system-deps:
	$(call apt_install,$(SYSTEM_PACKAGES))

test-system-deps:
	$(call apt_install,$(TEST_SYSTEM_PACKAGES))

demo: $(VENV)/.installed-runtime
	$(VENV)/bin/quaketag demo --out $(DEMO_OUT)

test: $(VENV)/.installed-dev
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	QUAKETAG_GROUND_MOTIONS=$(GROUND_MOTIONS) $(PY) -m pytest -q

lint: $(VENV)/.installed-dev
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

bench: $(VENV)/.installed-dev
	$(PY) -m bench.friction_models
	$(PY) -m bench.sliding_spectra --ground-motions $(GROUND_MOTIONS)
	$(PY) -m bench.sampling_rate
	$(PY) -m bench.denoise --ground-motions $(GROUND_MOTIONS)
	$(PY) -m bench.sync --ground-motions $(GROUND_MOTIONS)
	$(PY) -m bench.restore_error --ground-motions $(GROUND_MOTIONS)
	$(PY) -m bench.assess --ground-motions $(GROUND_MOTIONS)

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache .ruff_cache
