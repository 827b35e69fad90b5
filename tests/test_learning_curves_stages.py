"""Learning curves that say what they show (issue 18): reward terms as weighted per-step means with the run's
own weights (weight-0 terms named, not drawn), the stages of a job one after another on the step axis, legends
by stage and setting, and a command line with --help.

Runs are written by smat_env.RunLogger itself, so the recorded arguments are read back from the same
TensorBoard text a stage script leaves in its run folder."""

import os
import subprocess
import sys

import numpy as np
import pytest

import evaluate as ev
import smat.learning_curves as lc
import smat_env

SUMS = dict(r_fwd=(8.0, 12.0), r_muscle=(-3.0, -5.0), r_delta_a=(10.0, 20.0), r_qpos=(15.0, 30.0), r_qvel=(5.0, 9.0),
            r_hip_act=(-2.0, -4.0), r_exo=(0.0, 0.0), r_delta_tau=(0.0, 0.0), r_constraint=(-1.0, -1.5),
            r_foot=(-0.2, -0.1))


def write_run(run_dir, stage, n=6, steps_per_iter=1000, hyper=None):
    """A run folder as a stage script of ``stage`` leaves it: RunLogger's TensorBoard text of ``hyper`` and a
    progress.csv whose per-episode term sums go linearly between SUMS' ends and whose return is their sum
    weighted with the weights the run trained with (Table I and ``hyper['weights']``), as the env computes it."""
    hyper = {**dict(exp_name=lc.DEFAULT_EXP_NAMES[stage], seed=1, weights={}), **(hyper or {})}
    weights = smat_env.stage_config(stage, weights=hyper["weights"]).weights
    logger = smat_env.RunLogger(run_dir, hyper, num_iterations=n, plot_every_s=1e9)
    length = np.linspace(25.0, 50.0, n)
    for k in range(n):
        sums = {t: a + (b - a) * k / (n - 1) for t, (a, b) in SUMS.items()}
        stats = {"charts/episodes": 10.0, "charts/episodic_length": length[k],
                 "charts/episodic_length_s": length[k] * 0.02,
                 "charts/episodic_return": sum(weights[t] * v for t, v in sums.items())}
        stats.update({f"episode/{t}": v for t, v in sums.items()})
        logger.log((k + 1) * steps_per_iter, k + 1, stats)
    logger.close()  # draws learning_curve.png through smat.learning_curves.plot_run, as at the end of training
    return run_dir


def lines(ax):
    return {ln.get_label(): ln for ln in ax.get_lines() if not ln.get_label().startswith("_")}


def test_one_run_draws_weighted_per_step_means_with_its_recorded_weights(tmp_path):
    run = write_run(tmp_path / "runs" / "stage1_gait__1__1700000000", 1, hyper=dict(weights={"r_fwd": 2.0}))
    assert (run / "learning_curve.png").stat().st_size > 10_000  # RunLogger's own plot went through
    info = lc.run_info(run)
    assert info.stage == 1 and info.hyperparameters["weights"] == {"r_fwd": 2.0}
    assert info.weights["r_fwd"] == 2.0 and info.weights["r_qpos"] == 1.0 and info.weights["r_hip_act"] == 0.0
    cols = lc.read_progress(run)
    ax = lc.figure_run(cols, "t", info).get_axes()[4]
    assert ax.get_title().startswith("Reward terms: weighted per-step mean")
    assert "with the run's r_fwd=2" in ax.get_title()
    drawn = lines(ax)
    # Stage 1 weighs r_fwd, r_muscle, r_delta_a, r_qpos, r_qvel; the other five are weight 0: named, not drawn
    assert set(drawn) == {f"{t} (w {info.weights[t]:g})" for t in ("r_fwd", "r_muscle", "r_delta_a", "r_qpos",
                                                                   "r_qvel")} | {"sum: return / length"}
    legend_title = ax.get_legend().get_title().get_text().replace("\n", " ")
    assert legend_title.startswith("weight 0 here, not drawn:")
    assert all(t in legend_title for t in ("r_hip_act", "r_exo", "r_delta_tau", "r_constraint", "r_foot"))
    length = np.linspace(25.0, 50.0, 6)
    fwd = np.asarray(drawn["r_fwd (w 2)"].get_ydata())
    assert np.allclose(fwd, 2.0 * np.linspace(8.0, 12.0, 6) / length, rtol=1e-5)
    muscle = np.asarray(drawn["r_muscle (w 0.01)"].get_ydata())
    assert np.allclose(muscle, 0.01 * np.linspace(-3.0, -5.0, 6) / length, rtol=1e-5)
    # the weighted per-step terms add up to the team reward per step, return / length
    total = np.asarray(drawn["sum: return / length"].get_ydata())
    parts = sum(np.asarray(ln.get_ydata()) for label, ln in drawn.items() if label != "sum: return / length")
    assert np.allclose(parts, total, rtol=1e-5)


def test_without_recorded_arguments_the_folder_gives_the_stage_and_table_i_the_weights(tmp_path):
    run = write_run(tmp_path / "stage3_exo__1__1700000000", 3)
    for f in run.glob("events.out.tfevents.*"):
        f.unlink()  # a copied run without its TensorBoard file
    info = lc.run_info(run)
    assert info.stage == 3 and info.hyperparameters == {}
    assert info.weights == smat_env.stage_config(3).weights
    ax = lc.figure_run(lc.read_progress(run), "t", info).get_axes()[4]
    assert "Table I (the run's own arguments were not found)" in ax.get_title()
    assert "r_delta_tau" in ax.get_legend().get_title().get_text()  # weight 0 in Stage 3


def test_a_run_of_unknown_stage_draws_unweighted_per_step_means_and_says_so(tmp_path):
    run = write_run(tmp_path / "my_experiment", 2, hyper=dict(exp_name="my_experiment"))
    info = lc.run_info(run)
    assert info.stage is None and info.weights is None
    ax = lc.figure_run(lc.read_progress(run), "t", info).get_axes()[4]
    assert "unweighted per-step mean" in ax.get_title() and "weights are unknown" in ax.get_title()
    fwd = np.asarray(lines(ax)["r_fwd"].get_ydata())
    assert np.allclose(fwd, np.linspace(8.0, 12.0, 6) / np.linspace(25.0, 50.0, 6), rtol=1e-5)
    assert "sum: return / length" not in lines(ax)  # unweighted terms do not add up to the reward


def test_stages_are_drawn_one_after_another_and_named_by_stage_and_setting(tmp_path):
    runs = [write_run(tmp_path / "stage1_gait__1__1700000001", 1, n=5, steps_per_iter=200),
            write_run(tmp_path / "stage2_mass__1__1700000002", 2, n=4, steps_per_iter=100),
            write_run(tmp_path / "stage2_mass__2__1700000003", 2, n=7, steps_per_iter=100, hyper=dict(seed=2)),
            write_run(tmp_path / "stage4_coadapt__1__1700000004", 4, n=3, steps_per_iter=100,
                      hyper=dict(weights={"r_exo": 0.0}))]
    infos = [lc.run_info(r) for r in runs]
    labels = lc.run_labels(infos)
    assert labels == ["Stage 1", "Stage 2, seed 1", "Stage 2, seed 2", "Stage 4"]
    assert not any("1700000" in lb for lb in labels)  # no folder timestamps
    loaded = [(lb, lc.read_progress(r)) for lb, r in zip(labels, runs)]
    fig = lc.figure_runs(loaded, "t", infos)
    length_ax = fig.get_axes()[0]
    # Stage 1 ends at 1000 steps, the longer Stage 2 run at 700: Stage 2 starts at 1000, Stage 4 at 1700
    starts = {lb: float(np.asarray(ln.get_xdata())[0]) for lb, ln in lines(length_ax).items()}
    assert starts == {"Stage 1": 200.0, "Stage 2, seed 1": 1100.0, "Stage 2, seed 2": 1100.0, "Stage 4": 1800.0}
    verticals = sorted({float(ln.get_xdata()[0]) for ln in length_ax.get_lines() if ln.get_label().startswith("_")})
    assert verticals == [1000.0, 1700.0]
    assert "stages one after another" in fig._suptitle.get_text()
    # r_exo: weight 0 in Stages 1 and 2 (Table I) and in this Stage 4 run (its --weights): no panel at all
    titles = [ax.get_title().replace("\n", " ") for ax in fig.get_axes()]
    assert not any(t.startswith("r_exo") for t in titles)
    assert "weight 0 in every run (not drawn): r_exo" in fig._suptitle.get_text()
    hip = next(ax for ax in fig.get_axes() if ax.get_title().startswith("r_hip_act"))
    assert set(lines(hip)) == {"Stage 4"}
    assert "weight 0 in Stage 1, Stage 2, seed 1, Stage 2, seed 2 (not drawn)" in hip.get_title().replace("\n", " ")
    assert hip.get_title().startswith("r_hip_act: weighted per-step mean")
    # overlaid on request: every run from its own step 0
    fig = lc.figure_runs(loaded, "t", infos, layout="overlaid")
    assert {float(np.asarray(ln.get_xdata())[0]) for ln in lines(fig.get_axes()[0]).values()} == {100.0, 200.0}


def test_runs_of_one_stage_are_overlaid_and_labelled_by_what_differs(tmp_path):
    a = write_run(tmp_path / "x" / "stage4_coadapt__1__1700000005", 4, hyper=dict(load="smat_run/stage3.pt"))
    b = write_run(tmp_path / "y" / "stage4_coadapt__1__1700000006", 4, hyper=dict(load="smat_run/stage2.pt"))
    c = write_run(tmp_path / "z" / "stage4_coadapt__1__1700000006", 4, hyper=dict(load="smat_run/stage2.pt"))
    labels = lc.run_labels([lc.run_info(p) for p in (a, b, c)])
    assert labels[0] == "Stage 4, load stage3.pt"
    # b and c differ in nothing recorded: their folders tell them apart (same name here, so the paths)
    assert labels[1].startswith("Stage 4, load stage2.pt [") and labels[1] != labels[2]
    offsets, starts = lc.step_offsets([lc.run_info(p) for p in (a, b)], [6000.0, 6000.0])
    assert offsets == [0.0, 0.0] and starts == []


def test_chained_needs_every_runs_stage(tmp_path):
    runs = [lc.run_info(write_run(tmp_path / "stage1_gait__1__1", 1)),
            lc.run_info(write_run(tmp_path / "mine", 2, hyper=dict(exp_name="mine")))]
    with pytest.raises(lc.LearningCurveError, match="its stage is not known"):
        lc.step_offsets(runs, [1.0, 1.0], "chained")
    assert lc.step_offsets(runs, [1.0, 1.0]) == ([0.0, 0.0], [])  # auto: overlaid


def test_evaluate_curves_labels_runs_by_stage(tmp_path, capsys):
    s1 = write_run(tmp_path / "runs" / "stage1_gait__1__1700000001", 1)
    s2 = write_run(tmp_path / "runs" / "stage2_mass__1__1700000002", 2)
    out = tmp_path / "eval" / "learning_curves.png"
    assert ev.main(["curves", str(s1), str(s2), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "Stage 1: 6 iterations, 6,000 steps" in text and "Stage 2: 6 iterations" in text
    assert "1700000" not in text and out.stat().st_size > 10_000


def test_command_line_help_and_errors(tmp_path):
    def cli(*args):  # python -m smat.learning_curves, from a folder elsewhere (the repository on PYTHONPATH)
        env = dict(os.environ, PYTHONPATH=str(lc.Path(lc.__file__).resolve().parent.parent))
        return subprocess.run([sys.executable, "-m", "smat.learning_curves", *map(str, args)], capture_output=True,
                              text=True, timeout=120, cwd=tmp_path, env=env)

    help_ = cli("--help")
    assert help_.returncode == 0 and help_.stdout.startswith("usage: python -m smat.learning_curves")
    assert "weighted per-step" not in help_.stderr and "--layout {auto,chained,overlaid}" in help_.stdout
    assert "Learning curves of SMAT stage runs" in help_.stdout
    run = write_run(tmp_path / "stage1_gait__1__1700000001", 1)
    ok = cli(run, "--out", tmp_path / "one.png")
    assert ok.returncode == 0 and ok.stdout.strip() == f"wrote {tmp_path / 'one.png'}"
    assert (tmp_path / "one.png").stat().st_size > 10_000
    for args, message in (((tmp_path / "missing",), "file not found"), ((run, "--out", "x.jpg"), "must name a .png"),
                          ((run, run, "--labels", "a"), "1 label(s) for 2 run(s)")):
        bad = cli(*args)
        assert bad.returncode == 2 and message in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
        assert bad.stderr.startswith("python -m smat.learning_curves: error:")
