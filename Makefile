# Two entry points for a newcomer: `make demo` and `make test`.
# Each bootstraps .venv idempotently: the stamp is rebuilt only when a pyproject or the
# constraints change.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.apro3d-installed
PROJECTS := packages/box_ops packages/datasets3d packages/voxel_backbones packages/roi_refiners apps
PYPROJECTS := $(addsuffix /pyproject.toml,$(PROJECTS))

.PHONY: demo test lint bench venv

venv: $(STAMP)

$(STAMP): constraints.txt $(PYPROJECTS)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -c constraints.txt pip setuptools wheel
	$(PY) -m pip install -q --disable-pip-version-check -c constraints.txt \
		-e 'packages/box_ops[test]' \
		-e 'packages/datasets3d[test]' \
		-e 'packages/voxel_backbones[test]' \
		-e 'packages/roi_refiners[test]' \
		-e 'apps[test]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

demo: $(STAMP)
	$(PY) -m apro3d.app demo

lint: $(STAMP)
	$(VENV)/bin/ruff check .

bench: $(STAMP)
	for f in benchmarks/[!_]*.py; do $(PY) $$f || exit 1; done
