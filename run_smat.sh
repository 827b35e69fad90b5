#!/usr/bin/env bash
# SMAT end to end: Stage 1 -> 2 -> 3 -> 4, the simulation evaluation, then the device side on its outputs:
# the Stage 4 exo policy exported for the device, a dry run of deploy_exo.py on simulated motors, and the
# trial analysis of that run's log.
#
#   bash run_smat.sh                     # small budget with --preset fast (the CPU setting)
#   bash run_smat.sh paper               # the paper's budgets and PPO settings (~320 M + 160 M + 1.1 M + 66 M)
#   BACKEND=warp bash run_smat.sh paper  # the same on one GPU (MuJoCo Warp; pip install -r requirements-gpu.txt)
#   OUT=myrun bash run_smat.sh           # where checkpoints, logs and the evaluation go (default: smat_run/)
#
# The small budget uses `--preset fast` on every stage (smat_env.PRESETS; docs/fast_preset.md): 32 envs x
# 32 steps, 4 minibatches, 5 epochs, an adaptive learning rate, squashed muscle excitations, a wider
# r_qvel kernel, effort that costs, no leg-against-leg contacts. `paper` keeps every script's defaults
# (32 x 2048, minibatch 16384, 20 epochs, KL 0.01, lr 5e-5 / 3e-5). With BACKEND=warp the batch stays the
# paper's 65,536 samples, spread as 4096 worlds x 16 steps (docs/gpu.md, "Training on a GPU").
# The pipeline writes its outputs afresh: each stage replaces its checkpoint in $OUT (--overwrite).
set -euo pipefail
cd "$(dirname "$0")"
budget="${1:-small}"
out="${OUT:-smat_run}"
backend="${BACKEND:-cpu}"
case "$budget" in
  small)
    s1=614400; s2=61440; s3=61440; s4=122880
    preset=(--preset fast) ;;
  paper)
    s1=320000000; s2=160000000; s3=1100000; s4=66000000
    preset=() ;;
  *) echo "usage: bash run_smat.sh [small|paper]  (env: OUT=dir, BACKEND=cpu|warp)" >&2; exit 2 ;;
esac
case "$backend" in
  cpu) sizes=() ;;
  warp) sizes=(--num-envs 4096 --num-steps 16) ;;  # the paper's 65,536 samples per iteration
  *) echo "BACKEND must be cpu or warp, got '$backend'" >&2; exit 2 ;;
esac
if [ "$backend" = warp ] && [ "$budget" = small ]; then
  sizes=(--num-envs 1024 --num-steps 8)  # 8,192 samples per iteration
fi
mkdir -p "$out"
common=(--run-dir "$out/runs" --backend "$backend" "${preset[@]}" "${sizes[@]}" --overwrite)
python stage1_gait.py     --total-timesteps "$s1" --save "$out/stage1.pt" "${common[@]}"
python stage2_mass.py     --total-timesteps "$s2" --load "$out/stage1.pt" --save "$out/stage2.pt" "${common[@]}"
python stage3_exo.py      --total-timesteps "$s3" --load "$out/stage2.pt" --save "$out/stage3.pt" "${common[@]}"
python stage4_coadapt.py  --total-timesteps "$s4" --load "$out/stage3.pt" --save "$out/stage4.pt" "${common[@]}"
python evaluate.py curves "$out"/runs/stage1_gait__* "$out"/runs/stage2_mass__* "$out"/runs/stage3_exo__* \
  "$out"/runs/stage4_coadapt__* --out "$out/eval/learning_curves.png"
python evaluate.py sim --stage2 "$out/stage2.pt" --stage4 "$out/stage4.pt" --stage1 "$out/stage1.pt" --out-dir "$out/eval"
# the device side on these outputs: export the exo actor, rehearse on simulated motors, analyse the log
python deploy_exo.py --export "$out/stage4.pt" --policy "$out/exo_policy.npz"
mkdir -p "$out/trial_logs/sim"
python deploy_exo.py --limit 10 --dry-run --yes --policy "$out/exo_policy.npz" --duration 20 \
  --log "$out/trial_logs/sim/10Nm.csv"
python evaluate.py trial --logs-dir "$out/trial_logs" --out-dir "$out/eval/trial" --min-cycles 1
# end on the simulation's verdict (does the human walk at this budget?), not on the dry run's table above
grep -m1 '^Verdict:' "$out/eval/sim_table.md"
echo "done: checkpoints, exo_policy.npz and runs/ in $out/, evaluation in $out/eval/"
