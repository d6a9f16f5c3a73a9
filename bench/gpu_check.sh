#!/usr/bin/env bash
# GPU inference check (prepared; run on a CUDA machine or a Jetson Orin): PyTorch fp16, ONNX Runtime
# CUDA and TensorRT fp16/int8 for clvit-light and deeplabv3plus at 960x540, as clvit bench JSON rows.
# Record the figures with the GPU's name and the date in BENCHMARKS.md.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
nvidia-smi -L || true
"$PY" bench/gpu_check.py --size "${SIZE:-960x540}" --save "${OUT:-bench/gpu-check.json}" "$@"
