#!/usr/bin/env bash
# One prepared GPU check and measurement (for a lent CUDA machine): the device-marked tests on CUDA, a short
# `ogpo demo` on CUDA to the end, then the paper preset's OGPO+ actor and critic updates in
# fp32 and TF32, eager against torch.compile and CUDA graphs, and their fraction of the GPU's measured dense
# matmul throughput for the same GEMM shapes and of its nominal TF32 peak (PEAK_TF32_TFLOPS, default the H100
# SXM dense 494.7). Writes docs/results/cuda-<device>.txt and prints it.
#   bash benchmarks/cuda_paper_preset.sh            (needs a CUDA torch in .venv or on PATH)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || echo python )}
device=$($PY -c "import torch; print(torch.cuda.get_device_name(0).replace(' ', '-'))")
out=docs/results/cuda-${device}.txt
mkdir -p docs/results
{
  nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv || true
  OGPO_TEST_DEVICE=cuda $PY -m pytest -q -m device tests/ || echo "device tests FAILED on CUDA"
  $PY -m ogpo.cli demo --device cuda --train.env_steps 3000 --train.eval_every 1500 --final-episodes 10 \
    --run-dir "${TMPDIR:-/tmp}/ogpo-cuda-demo" || echo "ogpo demo FAILED on CUDA"
  $PY benchmarks/update_throughput.py --device cuda --presets paper,cpu --sections core,compile --repeats 10
  $PY benchmarks/update_throughput.py --device cuda --presets paper --sections core --repeats 10 --tf32 --peak-tflops "${PEAK_TF32_TFLOPS:-494.7}"
  $PY benchmarks/update_throughput.py --device cuda --presets paper --sections methods --repeats 5
} 2>&1 | tee "$out"
