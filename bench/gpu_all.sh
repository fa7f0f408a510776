#!/usr/bin/env bash
# Every GPU number of the project in one go: build the C++ extension against the local torch,
# the GPU-marked tests, the three kernel benchmarks and the whole-model benchmark. Logs and JSON
# results land in OUT (default bench/results); `python bench/report.py --results OUT` then
# writes BENCHMARKS.md and its plots.
#
#   bash bench/gpu_all.sh [OUT]                 # everything (about 25 min on an H100)
#   STAGES="tests kernels" bash bench/gpu_all.sh OUT
#   WINDOW_ARGS="--budget-s 60" MODEL_ARGS="--strides 2 3 --no-train" bash bench/gpu_all.sh OUT
#
# Stages run in the order build, tests, kernels, model; each step has its own time limit
# (seconds, from the environment: BUILD_S, TEST_S, KERNEL_S, MODEL_S) so that one slow step
# cannot starve the rest, and each writes its log before the next starts. WINDOW_ARGS, ROW_ARGS,
# SINKHORN_ARGS and MODEL_ARGS pass extra options to the benchmarks (a subset for a short lease).
set -u
cd "$(dirname "$0")/.."
OUT=$(mkdir -p "${1:-bench/results}" && cd "${1:-bench/results}" && pwd)
STAGES=${STAGES:-build tests kernels model}
PY=${PYTHON:-python3}
export PYTHONUNBUFFERED=1

step() {  # step NAME SECONDS COMMAND... : run with a time limit, log to OUT/NAME.log
  local name=$1 limit=$2 start=$SECONDS
  shift 2
  timeout "$limit" "$@" > "$OUT/$name.log" 2>&1
  echo "$name: rc=$? ($((SECONDS - start)) s)" | tee -a "$OUT/steps.txt"
}

{
  nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv
  $PY -c "import sys, torch, triton; print(sys.version); print('torch', torch.__version__, 'triton', triton.__version__, torch.cuda.get_device_name())"
} > "$OUT/environment.txt" 2>&1

for stage in $STAGES; do
  case $stage in
    build)
      step build "${BUILD_S:-300}" $PY setup.py build_ext --inplace ;;
    tests)
      # The Triton suites compile many kernels: run them side by side (the GPU is not the limit).
      for suite in tests/ops/test_window_attention_triton.py tests/ops/test_sinkhorn_triton.py \
                   tests/ops/test_row_attention_triton.py tests/test_backends.py tests/test_tools_gpu.py; do
        step "$(basename "$suite" .py)" "${TEST_S:-600}" $PY -m pytest "$suite" -q -m gpu -p no:cacheprovider -rfE &
      done
      wait
      step test_cpp "${TEST_S:-600}" $PY -m pytest tests/ops/test_cpp.py -q -p no:cacheprovider -rfE ;;
    kernels)
      step bench_window "${KERNEL_S:-600}" $PY -m bench.window_attention --out "$OUT" ${WINDOW_ARGS:-}
      step bench_row "${KERNEL_S:-600}" $PY -m bench.row_attention --out "$OUT" ${ROW_ARGS:-}
      step bench_sinkhorn "${KERNEL_S:-600}" $PY -m bench.sinkhorn --out "$OUT" ${SINKHORN_ARGS:-} ;;
    model)
      step bench_model "${MODEL_S:-1500}" $PY bench/model.py --out "$OUT" ${MODEL_ARGS:-} ;;
    *)
      echo "unknown stage: $stage (build, tests, kernels, model)" >&2; exit 2 ;;
  esac
done
