#!/bin/bash
# The checks that need a GPU (issue 40), as one short run on a GPU machine, from the repository
# root: the CUDA tests (tests/test_render.py: render() on CUDA against the float64 reference;
# tests/test_train.py: the SSIM loss's written-out gradient on CUDA) and
# bench/gpu.py (the tiled torch rasterizer's time and peak memory against the dense reference).
# Needs python3 with torch (CUDA), numba, scipy and pytest; writes tests.log, gpu.json and gpu.log
# to $OUT (default out/gpu). About 3-5 minutes; the exit status is the tests'.
set -o pipefail
out=${OUT:-out/gpu}
mkdir -p "$out"
pkg=$(mktemp -d) && ln -s "$PWD" "$pkg/auto3r" || exit 1   # the repository as the package auto3r
export PYTHONPATH="$pkg" PYTHONUNBUFFERED=1
set -o pipefail   # a test run's status, not tee's
python3 -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.cuda.get_device_name(0), torch.__version__)" || exit 1
python3 -m pytest -q -p no:cacheprovider tests/test_render.py -k "cuda or tiled" 2>&1 | tee "$out/tests.log"
rc=$?
# in its own run: a module the machine cannot import must not stop the renderer's tests
python3 -m pytest -q -p no:cacheprovider tests/test_train.py -k cuda 2>&1 | tee -a "$out/tests.log" || rc=1
timeout 420 python3 bench/gpu.py --json "$out/gpu.json" 2>&1 | tee "$out/gpu.log"
exit $rc
