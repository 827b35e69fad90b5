#!/usr/bin/env bash
# The GPU check of the MuJoCo Warp backend, for one offline GPU machine (an H100 lent by the device tool):
# install the project's wheels, compile Warp's kernels while running the Warp tests on the GPU, then
#   python bench_env.py --backend warp --num-envs 1024 4096 8192
#   python bench_train.py throughput --backend warp
#   python stage1_gait.py --backend warp ...      (a Stage 1 learning run with the time that is left)
# writing everything under $OUT: gpu_check.log (all output), progress.csv and stage1_curve.png of the
# learning run, stage1_warp.pt (its checkpoint). The whole run stays inside GPU_CHECK_BUDGET_S (default 530 s)
# so that it fits one 600 s command.
#
# The machine has Python 3.12 with CUDA torch, numpy, scipy, matplotlib, tensorboard, pytest, hypothesis,
# but none of our other packages and no network. The wheels travel with the calls, one bundle per call
# (a call carries at most 64 MiB):
#   bash ../shared/tools/gpu-wheels.sh .whl           # here, once: .whl/bundle0 .. bundleK (git-ignored)
# then with the device tool, one call right after the other (the machine keeps git-ignored folders while
# it stays warm, about 30 s after each call):
#   run  command="bash gpu_check.sh receive 0"  carry=[".whl/bundle0"]       ... for each bundle but the last
#   run  command="bash gpu_check.sh run K"      carry=[".whl/bundleK"]  timeout_s=600
# `bash gpu_check.sh run` (no K) installs what has been received already. On a machine that has the
# project's requirements installed, GPU_CHECK_SKIP_INSTALL=1 skips the wheels. GPU_CHECK_DEVICE (default
# cuda), GPU_CHECK_SIZES (default "1024 4096 8192") and GPU_CHECK_STAGE1_ARGS (extra stage1_gait.py flags,
# e.g. "--num-envs 2 --num-steps 16") exist to try the script's plumbing on a CPU.
set -uo pipefail
cd "$(dirname "$0")"
OUT=${OUT:-$PWD/gpu_out}
mkdir -p "$OUT"
STORE=.wheelstore
LOG="$OUT/gpu_check.log"

receive() {  # copy one carried bundle into the store that stays on the machine between calls
  local n=$1
  [[ -d .whl/bundle$n ]] || { echo "gpu_check: .whl/bundle$n was not carried with this call" >&2; exit 2; }
  mkdir -p "$STORE" && cp .whl/bundle"$n"/* "$STORE"/ && echo "bundle $n received:" && ls -l "$STORE"
}

case "${1:-}" in
  receive) receive "${2:?usage: gpu_check.sh receive N}"; exit $? ;;
  run) [[ -n "${2:-}" ]] && { receive "$2" || exit $?; } ;;
  *) sed -n '2,22p' "$0"; exit 2 ;;
esac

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

# ---- install ----------------------------------------------------------------------------------------
if [[ -z "${GPU_CHECK_SKIP_INSTALL:-}" ]]; then
( cd "$STORE" 2>/dev/null && for w in *.part00; do [[ -e "$w" ]] || continue; b=${w%.part00}; cat "$b".part* > "$b" && rm "$b".part*; done )
if ! ls "$STORE"/warp_lang-*.whl >/dev/null 2>&1; then
  log "the wheel store lacks warp-lang (parts missing?): $(ls "$STORE" 2>/dev/null | tr '\n' ' ')"; exit 2
fi
log "installing $(ls "$STORE"/*.whl | wc -l) wheels into .site"
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target .site "$STORE"/*.whl 2>&1 | tail -3 | tee -a "$LOG"
export PYTHONPATH=$PWD/.site:$PWD
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>&1 | tee -a "$LOG"
python3 - <<'EOF' 2>&1 | tee -a "$LOG"
import sys, torch, mujoco, warp, mujoco_warp
print(f"python {sys.version.split()[0]} torch {torch.__version__} (cuda {torch.cuda.is_available()}) mujoco "
      f"{mujoco.__version__} warp {warp.__version__} mujoco_warp {mujoco_warp.__version__}")
EOF

# ---- 1. the Warp tests on the GPU (this also compiles the kernels of both models, cached afterwards) ----
SMAT_WARP_TEST_DEVICE=$DEVICE step "pytest tests/test_warp_env.py on $DEVICE" 300 \
  python3 -m pytest -q -x -p no:cacheprovider tests/test_warp_env.py

# ---- 2. environment throughput ------------------------------------------------------------------------
step "bench_env --backend warp" 150 python3 bench_env.py --backend warp --device "$DEVICE" --num-envs "${SIZES[@]}" --warp-steps 100

# ---- 3. training throughput (bench_train.py gains --backend with the stage scripts' Warp support) --------
# has_flag SCRIPT... FLAG: whether the script's --help lists FLAG (the scripts gain flags in other branches)
has_flag() { local flag=${*: -1} help; help=$(python3 "${@:1:$#-1}" --help 2>/dev/null); grep -q -- "$flag" <<< "$help"; }
device_flag() { has_flag "$@" --device && echo "--device $DEVICE"; }
if has_flag bench_train.py throughput --backend; then
  # shellcheck disable=SC2046
  step "bench_train throughput --backend warp" 120 python3 bench_train.py throughput --backend warp \
    $(device_flag bench_train.py throughput)
else
  log "SKIP bench_train: this bench_train.py has no --backend option yet"
fi

# ---- 4. a Stage 1 learning run with the rest of the budget (checkpoint written every iteration) ----------
if has_flag stage1_gait.py --backend; then
  RUN=/tmp/smat_stage1_warp
  rm -rf "$RUN"
  step "stage1_gait --backend warp" $(( $(left) - 20 )) python3 stage1_gait.py --backend warp $(device_flag stage1_gait.py) --seed 1 \
    --save "$OUT/stage1_warp.pt" --overwrite --run-dir "$RUN" ${GPU_CHECK_STAGE1_ARGS:-}
  progress=$(ls "$RUN"/*/progress.csv 2>/dev/null | head -1)
  if [[ -n "$progress" ]]; then
    cp "$progress" "$OUT/progress.csv"
    python3 -c "import sys, learning_curves as lc; lc.plot_run(sys.argv[1], sys.argv[2], title='Stage 1, Warp backend (gpu_check.sh)')" \
      "$OUT/progress.csv" "$OUT/stage1_curve.png" 2>&1 | tee -a "$LOG"
    log "$(( $(wc -l < "$OUT/progress.csv") - 1 )) iterations in progress.csv; last row: $(tail -1 "$OUT/progress.csv" | cut -c1-200)"
  else
    log "no progress.csv was written"
  fi
else
  log "SKIP stage1 learning run: this stage1_gait.py has no --backend option yet"
fi
log "done in $(elapsed) s; files in \$OUT: $(ls "$OUT" | tr '\n' ' ')"
