#!/usr/bin/env bash
# One iteration of the README main job's recipe (bf16) on the GPU, for the default model and any
# 0.5-1.5B instruct model in the local Hugging Face cache: the update's tokens per second and the
# peak GPU memory (benchmarks/cost/gpu_check.py). Under 10 minutes on one GPU; not part of CI.
#
#   bash benchmarks/cost/gpu_check.sh                                      # report on stdout
#   bash benchmarks/cost/gpu_check.sh --output docs/benchmarks/gpu_check.json
#   bash benchmarks/cost/gpu_check.sh --models default,Qwen/Qwen2.5-1.5B-Instruct
set -euo pipefail
cd "$(dirname "$0")/../.."
export HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1   # cached models only: nothing is downloaded
if command -v nvidia-smi >/dev/null 2>&1; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
fi
exec timeout 600 python benchmarks/cost/gpu_check.py "$@"
