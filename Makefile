# The two commands of the README:  make demo   and   make test
PY      ?= python3.11
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
OUT     ?= out/demo

.PHONY: demo test venv bench bench-active extension clean

$(STAMP): requirements.txt requirements-dev.txt pyproject.toml
	@command -v $(PY) >/dev/null || { echo "error: $(PY) not found: install Python 3.11"; exit 1; }
	$(PY) -m venv $(VENV)
	PYTHONNOUSERSITE=1 $(BIN)/python -m pip install -q --upgrade pip
	PYTHONNOUSERSITE=1 $(BIN)/python -m pip install -q -r requirements-dev.txt
	PYTHONNOUSERSITE=1 $(BIN)/python -m pip install -q --no-deps --no-build-isolation -e .
	touch $(STAMP)

venv: $(STAMP)

## Headless scan of the built-in default object: writes $(OUT)/asset.ply, metrics.json, compare.png ...
demo: $(STAMP)
	$(BIN)/auto3r scan --out $(OUT)

## The whole test suite (core tests, then Blender tests through the bpy module)
test: $(STAMP)
	PYTHONNOUSERSITE=1 $(BIN)/python -m pytest -q tests

bench: $(STAMP)
	$(BIN)/python bench/rasterizer.py --json out/bench/rasterizer.json
	$(BIN)/python bench/train.py --json out/bench/train.json

extension: $(STAMP)
	$(BIN)/python wheels/build_extension.py --out dist

clean:
	rm -rf $(VENV) dist build out

## Active-reconstruction benchmark (quick preset, ~30 min on 2 cores); pybullet only for its meshes
bench-active: $(STAMP)
	PYTHONNOUSERSITE=1 $(BIN)/python -m pip install -q pybullet==3.2.7
	$(BIN)/python bench/active.py --objects suzanne,duck,bunny --policies random,coverage,fisherrf --seeds 0,1 --preset quick --out out/bench/active
