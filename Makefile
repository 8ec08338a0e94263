# Two commands for a newcomer on a fresh Debian machine with Python 3.11:
#   make demo   set everything up, simulate the bundled three-camera scene and reconstruct it
#   make test   set everything up, run the whole test suite
#   make lint   ruff (style, imports, likely bugs) on everything, mypy on backend/ and experiments/
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
STAMP   = $(VENV)/.installed

.PHONY: setup demo simulate test lint test-all study bench clean extension extension-validate test-blender figures

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test,blender]"
	$(PY) -c "import flame_tomography.backend.opencl_model as m; print('OpenCL device:', m.choose_device().name)"
	touch $(STAMP)

demo: setup
	$(PY) -m flame_tomography demo --out out/demo

simulate: setup
	$(PY) -m flame_tomography simulate sample_scenes/paper_three_cameras_small.toml --out out/simulate

test: setup
	$(PY) -m pytest -q

lint: setup
	$(PY) -m ruff check .
	mkdir -p build/typecheck && ln -sfn ../.. build/typecheck/flame_tomography
	$(PY) -m mypy

test-all: setup
	$(PY) -m pytest -q -m "slow or not slow"

study: setup
	$(PY) -m flame_tomography study angular sample_scenes/paper_plenoptic_small.toml --out out/study_angular

bench: setup
	$(PY) -m flame_tomography bench --problem small --json out/bench_small.json
	$(PY) -m flame_tomography bench --problem medium --json out/bench_medium.json

extension: setup
	$(PY) tools/build_extension.py

extension-validate: setup
	$(PY) tools/build_extension.py --validate-only

test-blender: setup
	$(PY) -m pytest -q tests/blender

figures: setup
	$(PY) tools/render_readme_figures.py

clean:
	rm -rf out build dist wheels *.egg-info
