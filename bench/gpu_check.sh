#!/usr/bin/env bash
# The GPU check of the MuJoCo Warp backend, for one GPU machine with the project installed
# (pip install -r requirements.txt -r requirements-gpu.txt, plus a CUDA build of torch; docs/gpu.md):
# compile Warp's kernels while running the Warp tests on the GPU, then
#   python bench/bench_env.py --backend warp --num-envs 1024 4096 8192
#   python bench/bench_train.py throughput --backend warp
#   python stage1_gait.py --backend warp ...      (a Stage 1 learning run with the time that is left)
# writing everything under $OUT (default gpu_out/ at the repository root): gpu_check.log (all output),
# progress.csv and stage1_curve.png of the learning run, stage1_warp.pt (its checkpoint). The whole run stays
# inside GPU_CHECK_BUDGET_S (default 530 s).
#
#   bash bench/gpu_check.sh
#   OUT=gpu_h100 GPU_CHECK_BUDGET_S=1200 bash bench/gpu_check.sh
#
# GPU_CHECK_DEVICE (default cuda), GPU_CHECK_SIZES (default "1024 4096 8192") and GPU_CHECK_STAGE1_ARGS
# (extra stage1_gait.py flags, e.g. "--num-envs 2 --num-steps 16") exist to try the script's plumbing on
# Warp's CPU device: GPU_CHECK_DEVICE=cpu GPU_CHECK_SIZES="4 16" bash bench/gpu_check.sh
set -uo pipefail
SELF="$(cd "$(dirname "$0")" && pwd)/$(basename "$0")"
cd "$(dirname "$SELF")/.."  # the repository root: every path below is from there, as is a relative $OUT
case "${1:-}" in
  "") ;;
  -h|--help) sed -n '2,17p' "$SELF"; exit 0 ;;
  *) echo "gpu_check: no arguments expected, got '$*' (settings are environment variables; see --help)" >&2; exit 2 ;;
esac
OUT=${OUT:-$PWD/gpu_out}
mkdir -p "$OUT"
LOG="$OUT/gpu_check.log"

T0=$(date +%s)
BUDGET=${GPU_CHECK_BUDGET_S:-530}
elapsed() { echo $(( $(date +%s) - T0 )); }
left() { echo $(( BUDGET - $(elapsed) )); }
log() { echo "[gpu_check +$(elapsed)s] $*" | tee -a "$LOG"; }
# step NAME MAX_S CMD...: run CMD with its output in the log, at most MAX_S seconds and never past the budget
step() {
  local name=$1 max=$2; shift 2
  local t; t=$(left); (( t > max )) && t=$max
  if (( t < 20 )); then log "SKIP $name: only $(left) s of the budget left"; return 1; fi
  log "START $name (limit ${t} s): $*"
  timeout -k 10 --signal=INT "$t" "$@" 2>&1 | tee -a "$LOG"
  local rc=${PIPESTATUS[0]}
  log "END $name: exit $rc$( ((rc == 124)) && echo ' (time limit)')"
  return "$rc"
}
export PYTHONUNBUFFERED=1

DEVICE=${GPU_CHECK_DEVICE:-cuda}
read -r -a SIZES <<< "${GPU_CHECK_SIZES:-1024 4096 8192}"

# ---- 0. what this machine has: the GPU, the packages, and whether torch sees the device ---------------
if command -v nvidia-smi >/dev/null; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>&1 | tee -a "$LOG"
else
  log "no nvidia-smi on this machine"
fi
if ! GPU_CHECK_DEVICE=$DEVICE python3 - <<'EOF' 2>&1 | tee -a "$LOG"; then
import os, sys
try:
    import torch, mujoco, warp, mujoco_warp
except ImportError as e:
    sys.exit(f"gpu_check: {e}; install the project first: pip install -r requirements.txt -r requirements-gpu.txt "
             "and a CUDA build of torch (docs/gpu.md)")
print(f"python {sys.version.split()[0]} torch {torch.__version__} (cuda {torch.cuda.is_available()}) mujoco "
      f"{mujoco.__version__} warp {warp.__version__} mujoco_warp {mujoco_warp.__version__}")
if os.environ["GPU_CHECK_DEVICE"].startswith("cuda") and not torch.cuda.is_available():
    sys.exit(f"gpu_check: torch {torch.__version__} sees no CUDA device (a CPU build of torch, or no NVIDIA driver); "
             "install the CUDA build of the same torch version (docs/gpu.md)")
EOF
  log "stopped: the packages or the device are missing (above)"; exit 2
fi

# ---- 1. the Warp tests on the GPU (this also compiles the kernels of both models, cached afterwards) ----
SMAT_WARP_TEST_DEVICE=$DEVICE step "pytest tests/test_warp_env.py on $DEVICE" 300 \
  python3 -m pytest -q -x -p no:cacheprovider tests/test_warp_env.py

# ---- 2. environment throughput ------------------------------------------------------------------------
step "bench_env --backend warp" 150 python3 bench/bench_env.py --backend warp --device "$DEVICE" --num-envs "${SIZES[@]}" --warp-steps 100

# ---- 3. training throughput: training on the GPU against the Warp env alone, same batch ---------------
step "bench_train throughput --backend warp" 120 python3 bench/bench_train.py throughput --backend warp --device "$DEVICE"

# ---- 4. a Stage 1 learning run with the rest of the budget (checkpoint written every iteration) ----------
RUN=$(mktemp -d "${TMPDIR:-/tmp}/smat_stage1_warp.XXXXXX")
# shellcheck disable=SC2086  # GPU_CHECK_STAGE1_ARGS is a list of flags
step "stage1_gait --backend warp" $(( $(left) - 20 )) python3 stage1_gait.py --backend warp --device "$DEVICE" --seed 1 \
  --save "$OUT/stage1_warp.pt" --overwrite --run-dir "$RUN" ${GPU_CHECK_STAGE1_ARGS:-}
progress=$(ls "$RUN"/*/progress.csv 2>/dev/null | head -1)
if [[ -n "$progress" ]]; then
  cp "$progress" "$OUT/progress.csv"
  python3 -c "import sys, smat.learning_curves as lc; lc.plot_run(sys.argv[1], sys.argv[2], title='Stage 1, Warp backend (bench/gpu_check.sh)')" \
    "$OUT/progress.csv" "$OUT/stage1_curve.png" 2>&1 | tee -a "$LOG"
  log "$(( $(wc -l < "$OUT/progress.csv") - 1 )) iterations in progress.csv; last row: $(tail -1 "$OUT/progress.csv" | cut -c1-200)"
else
  log "no progress.csv was written"
fi
log "done in $(elapsed) s; files in \$OUT: $(ls "$OUT" | tr '\n' ' ')"
