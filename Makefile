# Two set-up commands (see README): `make repro` and `make test`. Everything else is optional.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-$(shell cat requirements.lock pyproject.toml scripts/install.sh | sha256sum | cut -c1-12)
# Debian packages the Python wheels need at run time (OpenCV's GL and GLib libraries).
DEBIAN_PACKAGES := libgl1 libglib2.0-0
# Debian packages only the tests need: the browser test of `make ui` (tests/test_ui_browser.py) drives
# Chromium through Debian's chromedriver. `make repro` does not install them.
TEST_DEBIAN_PACKAGES := chromium chromium-driver
UI_PORT ?= 5000
export OMP_NUM_THREADS ?= 1
export MLFLOW_DISABLE_TELEMETRY := true

.PHONY: install system-deps test-system-deps repro test lint format ui exp lock clean-venv bench check-repro

install: system-deps $(STAMP)

# $(call apt_install,PACKAGES): apt-get install those of PACKAGES that are missing (sudo unless root).
define apt_install
@missing=""; for p in $(1); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
if [ -n "$$missing" ]; then \
  echo "installing Debian packages:$$missing"; \
  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
fi
endef

system-deps:
	$(call apt_install,$(DEBIAN_PACKAGES))

test-system-deps:
	$(call apt_install,$(TEST_DEBIAN_PACKAGES))

$(STAMP): requirements.lock pyproject.toml scripts/install.sh
	scripts/install.sh $(VENV) $(PYTHON)  # uv with pip's index settings; pip where uv fails
	$(PY) -c "import lapla.serve.proto as p; p.generate(force=True)"  # gRPC stubs of the driver service
	rm -f $(VENV)/.installed-* && touch $@

repro: install
	$(VENV)/bin/lapla params check  # every section, before DVC touches an output
	PATH=$(abspath $(VENV))/bin:$$PATH dvc repro

test: install test-system-deps lint
	PATH=$(abspath $(VENV))/bin:$$PATH $(PY) -m pytest -q -n 2 --dist loadfile  # two workers, a test file each

# ruff ([tool.ruff] in pyproject.toml): the formatting and the lint `make test` checks first.
lint: install
	$(VENV)/bin/ruff format --check --diff .
	$(VENV)/bin/ruff check .

# Apply ruff's formatting and its safe lint fixes (review the diff: `make lint` must pass after).
format: install
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

# Run the pipeline as a DVC experiment with a scale-up profile's overrides (validated first).
exp: install
	@test -n "$(PROFILE)" || { echo "usage: make exp PROFILE=configs/profiles/NAME.yaml" >&2; exit 2; }
	$(VENV)/bin/lapla params profile $(PROFILE) > .dvc/tmp/profile.args
	xargs -a .dvc/tmp/profile.args -d '\n' printf -- '-S\n%s\n' | \
	  PATH=$(abspath $(VENV))/bin:$$PATH xargs -d '\n' dvc exp run $(EXP_ARGS)

# Rerun the whole pipeline in a throwaway clone of HEAD and compare every metric against the
# committed one (configs/repro_tolerance.yaml); exit 1 naming each metric that moved.
check-repro: install
	PATH=$(abspath $(VENV))/bin:$$PATH $(PY) scripts/check_repro.py $(CHECK_ARGS)

# Benchmarks (see README "Benchmarks"): reports/bench/*.json, table.md, and the README's table.
bench: install
	PATH=$(abspath $(VENV))/bin:$$PATH $(PY) benchmarks/run.py --readme $(BENCH_ARGS)

# The MLflow UI on the local store (sqlite:///<repo>/mlflow.db), on http://127.0.0.1:$(UI_PORT): prints the URL of
# the lapla experiment's runs table with the headline columns once the server answers; Ctrl-C stops it.
ui: install
	$(PY) scripts/ui.py --port $(UI_PORT)

# Re-resolve the pinned set from pyproject's direct dependencies (then review the diff).
lock:
	$(PY) -m pip install -q --dry-run --ignore-installed --report /tmp/lapla-lock.json ".[test]"
	$(PY) -c "import json; r = json.load(open('/tmp/lapla-lock.json')); \
	  print('\n'.join(sorted(f\"{i['metadata']['name']}=={i['metadata']['version']}\" for i in r['install'] if i['metadata']['name'] != 'lapla')))" > requirements.lock.new
	@echo "wrote requirements.lock.new"

clean-venv:
	rm -rf $(VENV)
