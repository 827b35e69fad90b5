#!/usr/bin/env bash
# SMAT end to end: Stage 1 -> Stage 2 -> Stage 3 -> Stage 4, then the simulation evaluation.
#
#   bash run_smat.sh            # small budget: the whole pipeline in about 10 minutes on 2 cores
#   bash run_smat.sh paper      # the paper's budgets (Table II / Sec. III: ~320 M + 160 M + 1.1 M + 66 M steps)
#   OUT=myrun bash run_smat.sh  # where checkpoints, logs and the evaluation go (default: smat_run/)
#
# Every stage keeps the paper's PPO settings (32 envs x 2048 steps per iteration); the small budget only
# shortens each stage to a few PPO iterations, so it shows the pipeline working, not the paper's results.
set -euo pipefail
cd "$(dirname "$0")"
budget="${1:-small}"
out="${OUT:-smat_run}"
case "$budget" in
  small) s1=262144; s2=65536; s3=65536; s4=131072 ;;
  paper) s1=320000000; s2=160000000; s3=1100000; s4=66000000 ;;
  *) echo "usage: bash run_smat.sh [small|paper]" >&2; exit 2 ;;
esac
mkdir -p "$out"
common=(--run-dir "$out/runs")
python stage1_gait.py     --total-timesteps "$s1" --save "$out/stage1.pt" "${common[@]}"
python stage2_mass.py     --total-timesteps "$s2" --load "$out/stage1.pt" --save "$out/stage2.pt" "${common[@]}"
python stage3_exo.py      --total-timesteps "$s3" --load "$out/stage2.pt" --save "$out/stage3.pt" "${common[@]}"
python stage4_coadapt.py  --total-timesteps "$s4" --load "$out/stage3.pt" --save "$out/stage4.pt" "${common[@]}"
python evaluate.py sim --stage2 "$out/stage2.pt" --stage4 "$out/stage4.pt" --stage1 "$out/stage1.pt" --out-dir "$out/eval"
