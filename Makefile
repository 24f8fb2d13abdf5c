# Two entry points for a newcomer: `make demo` and `make test`.
# Each bootstraps .venv idempotently: the stamp is rebuilt only when a pyproject or the
# constraints change. Supported: CPython 3.10-3.13 on Linux x86_64 (checked first, before any install).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.apro3d-installed
# test workers (pytest-xdist): one per core, at most 4 (each holds its own torch and test world)
TEST_WORKERS ?= auto
PROJECTS := packages/box_ops packages/datasets3d packages/voxel_backbones packages/roi_refiners apps
PYPROJECTS := $(addsuffix /pyproject.toml,$(PROJECTS))
# setuptools prints a ten-line notice per editable project ("Editable installation"); it says nothing
# that applies here (src layout), so the bootstrap silences it and prints its own steps instead.
PIP := PYTHONWARNINGS='ignore:Editable installation' $(PY) -m pip install -q --disable-pip-version-check \
	-c constraints.txt

.PHONY: demo test lint bench venv demo-model

venv: $(STAMP)

$(STAMP): constraints.txt $(PYPROJECTS) tools/check_python.py
	@if test -x $(PY); then $(PY) tools/check_python.py; else $(PYTHON) tools/check_python.py; fi
	@echo "apro3d: [1/3] creating $(VENV) with $$($(PYTHON) -c 'import sys; print(sys.executable)')"
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@echo "apro3d: [2/3] pinned pip, setuptools, wheel"
	@$(PIP) pip setuptools wheel
	@echo "apro3d: [3/3] the five projects (editable, with test extras) and ruff; the first time this" \
		"downloads torch and spconv (up to a few GB where pip takes torch's CUDA build)"
	@$(PIP) ruff \
		-e 'packages/box_ops[test]' \
		-e 'packages/datasets3d[test]' \
		-e 'packages/voxel_backbones[test]' \
		-e 'packages/roi_refiners[test]' \
		-e 'apps[test]'
	@touch $(STAMP)
	@echo "apro3d: $(VENV) ready"

test: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --maxprocesses 4 --dist worksteal --durations=25

demo: $(STAMP)
	$(PY) -m apro3d.app demo

lint: $(STAMP)
	$(VENV)/bin/ruff check .

bench: $(STAMP)
	for f in benchmarks/[!_]*.py; do $(PY) $$f || exit 1; done

# The demo's committed model (apps/models/synthetic_apro3d, see apro3d.app.demo_model): one learning-curve
# point of SECOND + RFE on the demo's 96 training frames (a val split of 120 frames to score it), then
# exported as weights only. Hours on a 2-core CPU; --resume continues an interrupted run.
DEMO_MODEL_STEPS ?= 2400
DEMO_MODEL_OUT ?= out/demo_model
demo-model: $(STAMP)
	$(PY) -m apro3d.app.cli curves configs/synthetic/apro3d.yaml --steps $(DEMO_MODEL_STEPS) --seeds 0 \
		--out $(DEMO_MODEL_OUT) --root data/synthetic_val120 --set data.synthetic.frames=216 \
		--set data.synthetic.val_frames=120 --set train.progress=false --resume
	$(PY) -m apro3d.app.demo_model $(DEMO_MODEL_OUT)/apro3d/steps$(DEMO_MODEL_STEPS)/seed0 \
		--data-root data/synthetic_val120 --machine "$$(uname -m), $$(nproc) cores" \
		--command "make demo-model DEMO_MODEL_STEPS=$(DEMO_MODEL_STEPS)"
