# The two commands of the README:  make demo   and   make test
PY      ?= python3.11
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
OUT     ?= out/demo

.PHONY: demo test venv bench extension clean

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
