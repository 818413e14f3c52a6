# Quick start: `make demo` (generate + summarise a small dataset), `make test`.
# Both create .venv/ and install everything through `make install` on first use.
# bash for `set -o pipefail` in the install recipe.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
STAMP := $(VENV)/.installed

.PHONY: install system-deps demo test test-unit bench check-lerobot clean

install: $(STAMP)

$(STAMP): pyproject.toml Makefile
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	# CPU build of torch first, so no dependency pulls a CUDA build.
	$(PIP) install -q torch==2.13.0
	# holosoma ships the pretrained ONNX walking policies; its heavy runtime deps are not needed.
	$(PIP) install -q --no-deps holosoma-inference==0.1.3
	# pip then lists holosoma's missing runtime deps as conflicts: expected, so those lines are
	# filtered out (every other line and pip's exit status are kept).
	set -o pipefail; $(PIP) install -q -e '.[test,ray,gpu]' 2>&1 | awk -f scripts/drop_holosoma_conflicts.awk
	touch $(STAMP)

demo: install
	$(VENV)/bin/falldata demo

# Headless Chromium renders the HTML report in tests/view/test_report.py. Installed only when it
# is missing and apt-get exists; where that fails (no root, no network) `make test` still
# runs and that one check skips.
system-deps:
	@if command -v chromium >/dev/null 2>&1; then :; \
	elif ! command -v apt-get >/dev/null 2>&1; then \
	  echo "note: chromium missing and no apt-get: the report rendering test will skip"; \
	else (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium) \
	  || echo "warning: installing chromium failed: the report rendering test will skip"; fi

test: install system-deps
	$(PY) -m pytest

# The fast layer alone (pure functions and constructed scenes, under a minute); skip the
# integration layer locally with `pytest -m "not integration"`.
test-unit: install
	$(PY) -m pytest -m unit

bench: install
	$(PY) bench/generate.py

# LeRobot compatibility: lerobot's own LeRobotDataset reads a freshly generated dataset.
# Builds its own venv (.venv-lerobot, pinned lerobot; not part of `make test`), see the script.
check-lerobot: install
	scripts/check_lerobot.sh

clean:
	rm -rf $(VENV) .venv-lerobot build *.egg-info
