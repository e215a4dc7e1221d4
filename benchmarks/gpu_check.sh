#!/usr/bin/env bash
# The GPU check (updates/s at the paper's sizes), for one CUDA GPU (at most 8 minutes on one H100):
#   1. the test suite without the tests marked slow, on CUDA (device="auto" puts every test's model on the GPU);
#   2. benchmarks/throughput.py at the paper's sizes on CUDA, one repeat: updates/s of each part and the projected
#      hours for 1M updates, written to benchmarks/results/throughput_cuda.{md,json}.
# Run from anywhere, in the project's environment: bash benchmarks/gpu_check.sh
set -euo pipefail
cd "$(dirname "$0")/.."
python - <<'PY'
import sys

import torch

if not torch.cuda.is_available():
    sys.exit("gpu_check.sh needs a CUDA GPU: torch.cuda.is_available() is False")
print(f"torch {torch.__version__}, {torch.cuda.get_device_name(0)}")
PY
start=$SECONDS
timeout 300 python -m pytest -q -x -m "not slow" -p no:cacheprovider tests/
echo "tests on CUDA: $((SECONDS - start)) s"
start=$SECONDS
timeout 180 python benchmarks/throughput.py --device cuda --repeats 1
echo "throughput benchmark on CUDA: $((SECONDS - start)) s"
