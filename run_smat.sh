#!/usr/bin/env bash
# SMAT end to end.
#
#   bash run_smat.sh                     # the shipped chain: what the project does, on the checkpoints it ships,
#                                        # ending on the verdict table (its time: docs/benchmarks.md)
#   SEED=2 bash run_smat.sh recipe       # from zero to the verdict with the recipe (--preset recipe, docs/recipe.md):
#                                        # Stages 1 -> 4, the reward-neutral control (f), the effect and the verdict;
#                                        # <= 14.9 M steps (its steps/s and hours: docs/recipe.md)
#   bash run_smat.sh demo                # a DEMONSTRATION of the scripts and hand-offs from zero at a tiny budget
#                                        # (--preset fast, 0.9 M steps): its human does not walk
#   bash run_smat.sh paper               # the paper's budgets and PPO settings (~320 M + 160 M + 1.1 M + 66 M)
#   BACKEND=warp bash run_smat.sh paper  # the same on one GPU (MuJoCo Warp; pip install -r requirements-gpu.txt)
#   OUT=myrun bash run_smat.sh           # where checkpoints, logs and the evaluation go (default: smat_run/;
#                                        # recipe: smat_recipe/seed$SEED/)
#   FRESH=1 bash run_smat.sh             # start over: replace what an earlier run of this command wrote
#   SPREAD=1 bash run_smat.sh            # measure each verdict line's spread here (+-1e-9 rad on the starts; the
#                                        # shipped mode reads the committed one, the recipe always measures it)
#
# Every mode continues where it stopped: run the same command again and each stage goes on from its checkpoint
# (--resume; a finished or picked one is left as it is), each evaluation that has its output is skipped. FRESH=1
# replaces them (--overwrite).
#
# shipped (the default), seven steps:
#   1. the shipped Stage 2 human meets the walking goal: bench/bench_train.py walks on checkpoints/stage2.pt (Stage 4's
#      walking is the verdict's line, from step 4's 30 episodes: one measure per line)
#   2. training works: a short Stage 3 from checkpoints/stage2.pt, 3. then a short Stage 4 from it (into $OUT;
#      a demonstration of the scripts and the hand-off, not a trained exo), their learning curves
#   4. the evaluation of the shipped checkpoints: evaluate.py effect (Stage 2, SMAT, controls (f) and (b), the fault
#      case, the exo on the Stage 2 human at 10 and 15 N m; 30 episodes each), sim and ablation
#   5. the shipped Stage 4's exo exported for the device, 6. a 20 s dry run of deploy_exo.py with it on
#      simulated motors, 7. the trial analysis of its log, then the verdict table
# demo / paper: Stages 1 -> 4 into $OUT at that budget, then steps 4-7 on $OUT's checkpoints.
# recipe: the stages one after another into $OUT (each picked by its rule, docs/recipe.md), then the effect
#   against (f), the walking lines on the benchmark's starts and the verdict; JOBS=2 runs SMAT and (f) side by side.
set -euo pipefail
cd "$(dirname "$0")"
mode="${1:-shipped}"
out="${OUT:-smat_run}"
if [ "$mode" = recipe ]; then
  seed="${SEED:?recipe: give the seed, e.g. SEED=2 bash run_smat.sh recipe}"
  out="${OUT:-smat_recipe/seed$seed}"
fi
backend="${BACKEND:-cpu}"
fresh="${FRESH:-0}"
spread="${SPREAD:-0}"
case "$spread" in 0|1) ;; *) echo "SPREAD must be 0 or 1, got '$spread'" >&2; exit 2 ;; esac
case "$mode" in
  shipped) ;;
  recipe) ;;
  demo)    s1=614400; s2=61440; s3=65536; s4=131072; preset=(--preset fast)
           echo "=== demo: a DEMONSTRATION of Stages 1 -> 4 at a tiny budget (0.9 M steps). Its human does not walk and"
           echo "    its exo is not trained; for a walking human from zero run: SEED=2 bash run_smat.sh recipe ===" ;;
  scratch) echo "run_smat.sh scratch is now 'demo' (a demonstration: its human does not walk); the from-zero" \
                "reproduction is 'SEED=2 bash run_smat.sh recipe'" >&2; exit 2 ;;
  paper)   s1=320000000; s2=160000000; s3=1114112; s4=66000000; preset=() ;;
  *) echo "usage: bash run_smat.sh [shipped|recipe|demo|paper]  (env: SEED=n, OUT=dir, BACKEND=cpu|warp, FRESH=1, JOBS=1|2)" >&2
     exit 2 ;;
esac
case "$backend" in
  cpu) sizes=() ;;
  warp) sizes=(--num-envs 4096 --num-steps 16) ;;  # the paper's 65,536 samples per iteration
  *) echo "BACKEND must be cpu or warp, got '$backend'" >&2; exit 2 ;;
esac
if [ "$backend" = warp ] && [ "$mode" = demo ]; then
  sizes=(--num-envs 1024 --num-steps 8)  # 8,192 samples per iteration
fi
if [ "$fresh" = 1 ]; then again=(--overwrite); else again=(--resume); fi

mkdir -p "$out/eval"
t0=$(date +%s)
# step N/7 with the time so far and an estimate of what is left (the quiet 2-core machine's step times, s)
est=(20 20 25 160 5 25 10)
step() {
  local k=$1; shift
  local left=0 i
  for ((i = k - 1; i < 7; i++)); do left=$((left + est[i])); done
  printf '\n=== step %d/7: %s  (%d s so far, ~%d min left) ===\n' "$k" "$*" $(( $(date +%s) - t0 )) $(( (left + 59) / 60 ))
}
done_already() {  # an evaluation's output exists and FRESH is not set: skip it
  [ "$fresh" != 1 ] && [ -e "$1" ] && echo "  (skipped: $1 exists; FRESH=1 redoes it)"
}

if [ "$mode" = recipe ]; then
  # From zero to the verdict with --preset recipe (docs/recipe.md). Each stage picks its output by its rule and
  # hands it to the next (--load); run again after Ctrl-C or a kill and each stage goes on with --resume.
  jobs="${JOBS:-1}"
  case "$jobs" in 1|2) ;; *) echo "JOBS must be 1 or 2 (Stage 4 and its control one after the other, or side by side), got '$jobs'" >&2; exit 2 ;; esac
  one=(--seed "$seed" --preset recipe --run-dir "$out" --env-workers 1 --torch-threads 1 "${again[@]}")
  python -m smat.recipe plan
  echo "=== recipe, seed $seed, into $out/ (one core per run; JOBS=$jobs) ==="
  mkdir -p "$out/eval"
  progress() { printf '\n=== %s  (%d s so far) ===\n' "$*" $(( $(date +%s) - t0 )); python -m smat.recipe status "$out"; }
  progress "recipe 1/6: Stage 1 from a fresh init"
  python stage1_gait.py --save "$out/stage1.pt" --run-name stage1_run "${one[@]}"
  python -m smat.recipe picked "$out/stage1.pt"
  progress "recipe 2/6: Stage 2 from its pick"
  python stage2_mass.py --load "$out/stage1.pt" --save "$out/stage2.pt" --run-name stage2_run "${one[@]}"
  python -m smat.recipe picked "$out/stage2.pt"
  progress "recipe 3/6: Stage 3"
  python stage3_exo.py --load "$out/stage2.pt" --save "$out/stage3.pt" --run-name stage3_run "${one[@]}"
  progress "recipe 4/6: Stage 4 (SMAT) and the reward-neutral control (f), from the same Stage 3"
  smat=(python stage4_coadapt.py --load "$out/stage3.pt" --save "$out/stage4.pt" --run-name stage4_run "${one[@]}")
  neutral=(--exo-torque-scale 0 --weights r_exo 0 r_delta_tau 0)  # (f): no torque applied, no exo reward terms
  control_f=(python stage4_coadapt.py --load "$out/stage3.pt" --save "$out/control_f/stage4.pt" --run-name control_f/run "${neutral[@]}" "${one[@]}")
  if [ "$jobs" = 2 ]; then
    "${smat[@]}" & pid=$!
    trap 'kill "$pid" 2>/dev/null' EXIT  # a failed or interrupted (f) does not leave SMAT's run behind
    "${control_f[@]}"
    wait "$pid"
    trap - EXIT
  else
    "${smat[@]}"
    "${control_f[@]}"
  fi
  progress "recipe 5/6: the walking lines on the benchmark's starts, the gait's energetics, the device effect (N = 30)"
  python bench/bench_train.py walks --checkpoint "$out/stage2.pt" --episodes 10
  if ! done_already "$out/eval/energetics/energetics_metrics.json"; then
    python evaluate.py energetics --checkpoint "$out/stage2.pt" --out-dir "$out/eval/energetics"
  fi
  effect=(python evaluate.py effect --smat "$out/stage4.pt" --stage2 "$out/stage2.pt" --control-f "$out/control_f/stage4.pt")
  if ! done_already "$out/eval/effect/effect_metrics.json"; then
    "${effect[@]}" --out-dir "$out/eval/effect"
  fi
  for offset in 1e-9 -1e-9; do  # its spread: the same episodes from starts moved by +-1e-9 rad
    if ! done_already "$out/eval/effect_spread_$offset/effect_metrics.json"; then
      "${effect[@]}" --perturb-rad "$offset" --out-dir "$out/eval/effect_spread_$offset"
    fi
  done
  progress "recipe 6/6: the verdict"
  python evaluate.py verdict --effect "$out/eval/effect/effect_metrics.json" --out "$out/eval/verdict.md" \
    --spread "$out/eval/effect_spread_1e-9/effect_metrics.json" "$out/eval/effect_spread_-1e-9/effect_metrics.json"
  echo "done in $(( $(date +%s) - t0 )) s: checkpoints and run folders in $out/, evaluation in $out/eval/"
  exit 0
fi

if [ "$mode" = shipped ]; then
  stage2=checkpoints/stage2.pt; stage4=checkpoints/stage4.pt; control_f=checkpoints/chain_seed1/control_f/stage4.pt
  control_b=checkpoints/chain_seed1/control_b/stage4.pt
  step 1 "the shipped Stage 2 human meets the walking goal (deterministic, 10 x 10 s, starts 0-9)"
  python bench/bench_train.py walks --checkpoint "$stage2" --episodes 10
  # a short Stage 3 -> 4 into $OUT: the scripts, their logs and the checkpoint hand-off at work (4 iterations
  # of 2,048 samples each: a demonstration, not a trained exo; the shipped Stage 4 took 14 of 65,536)
  small=(--num-envs 8 --num-steps 256 --minibatch-size 1024 --total-timesteps 8192 --run-dir "$out/runs" --env-workers 2)
  step 2 "a short Stage 3 from $stage2"
  python stage3_exo.py --load "$stage2" --save "$out/stage3.pt" --run-name stage3_exo "${small[@]}" "${again[@]}"
  step 3 "a short Stage 4 from it, and the learning curves"
  python stage4_coadapt.py --load "$out/stage3.pt" --save "$out/stage4.pt" --run-name stage4_coadapt "${small[@]}" "${again[@]}"
  python evaluate.py curves "$out/runs/stage3_exo" "$out/runs/stage4_coadapt" --out "$out/eval/learning_curves.png"
else
  common=(--run-dir "$out/runs" --backend "$backend" "${preset[@]}" "${sizes[@]}" "${again[@]}")
  echo "=== Stages 1 -> 4 ($mode budget) into $out/ ==="
  python stage1_gait.py     --total-timesteps "$s1" --save "$out/stage1.pt" --run-name stage1_gait "${common[@]}"
  python stage2_mass.py     --total-timesteps "$s2" --load "$out/stage1.pt" --save "$out/stage2.pt" --run-name stage2_mass "${common[@]}"
  python stage3_exo.py      --total-timesteps "$s3" --load "$out/stage2.pt" --save "$out/stage3.pt" --run-name stage3_exo "${common[@]}"
  python stage4_coadapt.py  --total-timesteps "$s4" --load "$out/stage3.pt" --save "$out/stage4.pt" --run-name stage4_coadapt "${common[@]}"
  python evaluate.py curves "$out/runs/stage1_gait" "$out/runs/stage2_mass" "$out/runs/stage3_exo" \
    "$out/runs/stage4_coadapt" --out "$out/eval/learning_curves.png"
  stage2="$out/stage2.pt"; stage4="$out/stage4.pt"; control_f=""; control_b=""
fi

step 4 "the evaluation: the device effect (30 episodes per condition), sim, ablation"
controls=(${control_f:+--control-f "$control_f"} ${control_b:+--control-b "$control_b"})
if ! done_already "$out/eval/effect/effect_metrics.json"; then
  python evaluate.py effect --smat "$stage4" --stage2 "$stage2" "${controls[@]}" --out-dir "$out/eval/effect"
fi
# each verdict line's spread: the same episodes from starts moved by +-1e-9 rad (SPREAD=1 measures it here, ~2x this
# step's time; the shipped mode otherwise reads the runs committed for the shipped checkpoints, docs/effect_seed1/)
spread_runs=()
if [ "$spread" = 1 ]; then
  for offset in 1e-9 -1e-9; do
    if ! done_already "$out/eval/effect_spread_$offset/effect_metrics.json"; then
      python evaluate.py effect --smat "$stage4" --stage2 "$stage2" "${controls[@]}" --perturb-rad "$offset" --out-dir "$out/eval/effect_spread_$offset"
    fi
    spread_runs+=("$out/eval/effect_spread_$offset/effect_metrics.json")
  done
elif [ "$mode" = shipped ]; then
  spread_runs=(docs/effect_seed1/spread_plus/effect_metrics.json docs/effect_seed1/spread_minus/effect_metrics.json)
fi
if ! done_already "$out/eval/sim/sim_metrics.json"; then
  python evaluate.py sim --stage2 "$stage2" --stage4 "$stage4" --out-dir "$out/eval/sim"
fi
if ! done_already "$out/eval/ablation/ablation_metrics.json"; then
  python evaluate.py ablation --checkpoint "SMAT (Stage 3 + Stage 4)=$stage4" --out-dir "$out/eval/ablation"
fi
step 5 "the Stage 4 exo exported for the device ($stage4 -> $out/exo_policy.npz)"
python deploy_exo.py --export "$stage4" --policy "$out/exo_policy.npz"
step 6 "a 20 s dry run of deploy_exo.py on simulated motors at 10 N·m"
mkdir -p "$out/trial_logs/sim"
if ! done_already "$out/trial_logs/sim/10Nm.csv"; then
  python deploy_exo.py --limit 10 --dry-run --yes --policy "$out/exo_policy.npz" --duration 20 \
    --log "$out/trial_logs/sim/10Nm.csv"
fi
step 7 "the trial analysis of its log, and the verdict"
python evaluate.py trial --logs-dir "$out/trial_logs" --out-dir "$out/eval/trial" --min-cycles 1
# end on the verdict: the shipped (or this run's) Stage 4 against the paper, line by line
python evaluate.py verdict --effect "$out/eval/effect/effect_metrics.json" --dry-run-log "$out/trial_logs/sim/10Nm.csv" \
  --out "$out/eval/verdict.md" ${spread_runs[0]:+--spread "${spread_runs[@]}"}
echo "done in $(( $(date +%s) - t0 )) s: checkpoints, exo_policy.npz and runs/ in $out/, evaluation in $out/eval/"
