# Two commands for a newcomer on a fresh Debian machine with Python 3.11:
#   make demo   set everything up (an OpenCL runtime too where the bundled one fails: OPENCL_RUNTIME),
#               simulate the bundled three-camera scene and reconstruct it
#   make test   set everything up, run the whole test suite
#   make lint   ruff (style, imports, likely bugs) on everything, mypy on backend/ and experiments/
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
STAMP   = $(VENV)/.installed

.PHONY: setup demo simulate test test-host lint test-all study bench clean extension extension-validate test-blender figures \
        test-bpy

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test,blender]"
	tools/opencl_runtime.sh $(PY)     # an OpenCL device that works, else the host path (README "OpenCL devices")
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

# the suite again as on a machine where no OpenCL device works: every build made to fail and the
# system's drivers hidden (the host path; the OpenCL tests skip)
test-host: setup
	FLAME_TOMO_FAIL_BUILDS=all OCL_ICD_VENDORS=$$(mktemp -d) $(PY) -m pytest -q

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

# The headless Blender tests on another Blender line, with that bpy wheel from PyPI in a venv
# of its own (what the extension zip bundles: pyopencl, mako, scipy, PoCL; no matplotlib):
#   make test-bpy                   Blender 5.2 LTS (Python 3.13; CI runs this)
#   make test-bpy BPY=4.2.23        Blender 4.2 LTS (Python 3.11); also BPY=4.5.17, 5.1.2
# BPY_PYTHON: the Python of that line (python3.11 for 4.2-5.0, python3.13 for 5.1+, found on
# PATH or under pyenv); BPY_VENV: where the venv goes.
BPY        ?= 5.2.4
BPY_ABI     = $(if $(filter 4.% 5.0.%,$(BPY)),3.11,3.13)
BPY_PYTHON ?= $(shell for p in $$(command -v python$(BPY_ABI)) \
                  $$(ls -d $$(pyenv root 2>/dev/null)/versions/$(BPY_ABI).*/bin/python$(BPY_ABI) 2>/dev/null); do \
                  "$$p" -c "" 2>/dev/null && echo "$$p" && break; done)
BPY_VENV   ?= .venv-bpy-$(BPY)
BPY_NUMPY   = $(if $(filter 3.11,$(BPY_ABI)),"numpy<2","numpy>=2.2,<3")    # as that Blender ships it
BPY_OPENCV  = $(if $(filter 3.11,$(BPY_ABI)),"opencv-python-headless<4.12","opencv-python-headless>=4.10")

$(BPY_VENV)/.installed-$(BPY): Makefile
	@test -n "$(BPY_PYTHON)" || { echo "make test-bpy: no python$(BPY_ABI) for bpy $(BPY); set BPY_PYTHON"; exit 1; }
	$(BPY_PYTHON) -m venv $(BPY_VENV)
	$(BPY_VENV)/bin/python -m pip install --quiet --upgrade pip
	$(BPY_VENV)/bin/python -m pip install --quiet "bpy==$(BPY)" $(BPY_NUMPY) pytest pyopencl mako scipy \
	    "pocl-binary-distribution; platform_system == 'Linux'" $(BPY_OPENCV)
	touch $@

test-bpy: $(BPY_VENV)/.installed-$(BPY)
	mkdir -p build/bpy-path && ln -sfn ../.. build/bpy-path/flame_tomography
	PYTHONPATH=build/bpy-path $(BPY_VENV)/bin/python -m pytest -q -p no:cacheprovider tests/blender

figures: setup
	$(PY) tools/render_readme_figures.py

clean:
	rm -rf out build dist wheels *.egg-info .venv-bpy-*
