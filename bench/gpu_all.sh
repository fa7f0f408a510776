#!/usr/bin/env bash
# Every GPU number of the project in one go: build the C++ extension against the local torch,
# the GPU-marked tests, the launch-parameter search, the three kernel benchmarks and the
# whole-model benchmark. Logs and JSON results land in OUT (default bench/results);
# `python bench/report.py --results OUT` then writes BENCHMARKS.md and its plots.
#
#   bash bench/gpu_all.sh [OUT]                 # everything (about 25 min on an H100)
#   STAGES="tests kernels" bash bench/gpu_all.sh OUT
#   STAGES="build tests tune" TUNE_ARGS="--budget-s 40" bash bench/gpu_all.sh OUT
#   WINDOW_ARGS="--budget-s 60" MODEL_ARGS="--strides 2 3 --no-train" bash bench/gpu_all.sh OUT
#   ARCHIVE=/tmp/out/results.tgz bash bench/gpu_all.sh OUT   # OUT packed after every step
#
# STAGES picks any of build, tests, tune, kernels, model, memory (model: bench/model.py, then
# bench/profile_host.py; memory: bench/memory_peak.py's trace of the training step; tune:
# bench/tune.py's launch-parameter search, before the benchmarks, so that a short lease
# learns first what to ship). The build
# (CPU only) runs beside the GPU test suites, which are compile-bound and also run side by
# side; the benchmarks run one at a time after them, so that nothing else competes for the GPU.
# Each step has its own time limit (seconds, from the environment: BUILD_S, TEST_S, TUNE_S,
# KERNEL_S, MODEL_S, PROFILE_S, MEMORY_S; WINDOW_S, ROW_S, SINKHORN_S override KERNEL_S for
# one benchmark) so that
# one slow step cannot starve the rest, and each writes its log
# before the next starts; with pytest-timeout installed, no single test runs longer than
# PER_TEST_S. TUNE_ARGS, WINDOW_ARGS, ROW_ARGS, SINKHORN_ARGS and MODEL_ARGS pass extra options
# to the benchmarks (a subset for a short lease). ARCHIVE (a path outside OUT), when set, is
# rewritten atomically with all of OUT after every step, so a run cut off at any point still
# hands back what it finished.
set -u
cd "$(dirname "$0")/.."
OUT=$(mkdir -p "${1:-bench/results}" && cd "${1:-bench/results}" && pwd)
case "$(realpath -m "${ARCHIVE:-/}")/" in
  "$OUT"/*) echo "ARCHIVE must lie outside OUT ($OUT), got $ARCHIVE" >&2; exit 2 ;;
esac
STAGES=${STAGES:-build tests tune kernels model memory}
PY=${PYTHON:-python3}
export PYTHONUNBUFFERED=1

step() {  # step NAME SECONDS COMMAND... : run with a time limit, log to OUT/NAME.log
  local name=$1 limit=$2 start=$SECONDS
  shift 2
  timeout "$limit" "$@" > "$OUT/$name.log" 2>&1
  echo "$name: rc=$? ($((SECONDS - start)) s)" | tee -a "$OUT/steps.txt"
  if [ -n "${ARCHIVE:-}" ]; then
    tar czf "$ARCHIVE.$name.part" -C "$OUT" . && mv -f "$ARCHIVE.$name.part" "$ARCHIVE"
  fi
}

has_stage() { case " $STAGES " in *" $1 "*) return 0 ;; *) return 1 ;; esac; }

{
  nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv
  $PY -c "import sys, torch, triton; print(sys.version); print('torch', torch.__version__, 'triton', triton.__version__, torch.cuda.get_device_name())"
  echo "cpus $(nproc)"
} > "$OUT/environment.txt" 2>&1

for stage in $STAGES; do
  case $stage in
    build|tests|tune|kernels|model|memory) ;;
    *) echo "unknown stage: $stage (build, tests, tune, kernels, model, memory)" >&2; exit 2 ;;
  esac
done

# The CPU side (build, then the C++ tests) runs beside the GPU suites.
{ has_stage build && step build "${BUILD_S:-300}" $PY setup.py build_ext --inplace
  has_stage tests && step test_cpp "${TEST_S:-600}" $PY -m pytest tests/ops/test_cpp.py -q -p no:cacheprovider -rfE
} &
cpu_side=$!

if has_stage tests; then
  per_test=()
  $PY -c "import pytest_timeout" 2> /dev/null && per_test=(--timeout "${PER_TEST_S:-150}")
  suite_pids=()
  for suite in tests/ops/test_window_attention_triton.py tests/ops/test_sinkhorn_triton.py \
               tests/ops/test_row_attention_triton.py tests/ops/test_layer_norm.py tests/test_backends.py \
               tests/test_tools_gpu.py; do
    step "$(basename "$suite" .py)" "${TEST_S:-600}" \
      $PY -m pytest "$suite" -q -m gpu -p no:cacheprovider -rfE "${per_test[@]}" &
    suite_pids+=($!)
  done
  wait "${suite_pids[@]}"
fi
wait "$cpu_side"

if has_stage tune; then
  step tune "${TUNE_S:-400}" $PY -m bench.tune --out "$OUT" ${TUNE_ARGS:-}
fi
if has_stage kernels; then
  step bench_window "${WINDOW_S:-${KERNEL_S:-600}}" $PY -m bench.window_attention --out "$OUT" ${WINDOW_ARGS:-}
  step bench_row "${ROW_S:-${KERNEL_S:-600}}" $PY -m bench.row_attention --out "$OUT" ${ROW_ARGS:-}
  step bench_sinkhorn "${SINKHORN_S:-${KERNEL_S:-600}}" $PY -m bench.sinkhorn --out "$OUT" ${SINKHORN_ARGS:-}
fi
if has_stage model; then
  step bench_model "${MODEL_S:-1500}" $PY bench/model.py --out "$OUT" ${MODEL_ARGS:-}
  step profile_host "${PROFILE_S:-120}" $PY bench/profile_host.py --out "$OUT"
fi
if has_stage memory; then
  step memory_peak "${MEMORY_S:-150}" $PY bench/memory_peak.py --out "$OUT"
fi
