"""smat/learning_curves.py and `evaluate.py curves`: synthetic progress.csv files (with NaN rows, old runs lacking
the newer columns) -> valid PNGs; the numbers drawn are the file's; bad input is one clear error line."""

import math
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

import evaluate as ev
import smat.learning_curves as lc
import smat_env
import smat.spec

TERMS = ("r_fwd", "r_muscle", "r_qpos", "r_exo")


def write_progress(path, n=12, *, old=False, nan_rows=(3, 4, 9), seed=0):
    """A progress.csv like RunLogger's. ``old``: without episodic_length_s, speed and imitation columns.
    Rows in ``nan_rows`` are iterations where no episode finished (episode columns NaN)."""
    rng = np.random.default_rng(seed)
    cols = {"global_step": 4096 * np.arange(1, n + 1), "iteration": np.arange(1, n + 1),
            "charts/SPS": rng.uniform(400, 600, n), "charts/episodes": np.full(n, 100.0),
            "charts/episodic_return": np.linspace(1.4, 2.0, n), "charts/episodic_length": np.linspace(25, 50, n)}
    if not old:
        cols["charts/episodic_length_s"] = cols["charts/episodic_length"] * 0.02
    for k, term in enumerate(TERMS):
        cols[f"episode/{term}"] = np.zeros(n) if term == "r_exo" else np.linspace(0.1, 0.5, n) * (k + 1)
    if not old:
        cols["episode/forward_speed_m_s"] = np.linspace(0.8, 1.2, n)
        cols["episode/imitation_rmse_rad"] = np.linspace(0.42, 0.30, n)
    for name, v in cols.items():
        if name.startswith(("charts/episodic", "episode/")):
            v = v.astype(float)
            v[list(nan_rows)] = np.nan
            cols[name] = v
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        f.write(",".join(cols) + "\n")
        for i in range(n):
            f.write(",".join(f"{cols[c][i]:.6g}" for c in cols) + "\n")
    return path


def is_png(path):
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        return im.format == "PNG" and im.size[0] > 300 and im.size[1] > 300


def test_control_dt_matches_the_env():
    assert lc.CONTROL_DT_S == smat_env.CONTROL_DT_S


def test_run_weights_are_the_envs_without_the_env():
    """smat.learning_curves reads a run's weights from smat.spec (no simulator): the same as the env's
    StageConfig."""
    for stage in (1, 2, 3, 4):
        for overrides in (None, {}, {"r_exo": 0.0, "r_muscle": 0.5}):
            expected = smat_env.stage_config(stage, weights=overrides).weights
            assert smat.spec.stage_weights(stage, overrides) == expected
            assert list(smat.spec.stage_weights(stage, overrides)) == list(expected)  # the panels' order too
    for bad in ((1, {"r_nope": 1.0}), (5, None)):
        with pytest.raises(ValueError):
            smat.spec.stage_weights(*bad)
        with pytest.raises(ValueError):
            smat_env.stage_config(bad[0], weights=bad[1])


def test_importable_without_smat_env_or_torch():
    code = ("import sys, smat.learning_curves; bad = [m for m in ('smat_env', 'torch', 'mujoco', "
            "'matplotlib.pyplot') if m in sys.modules]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=lc.Path(lc.__file__).parent.parent)


def test_plot_run_new_and_old_runs(tmp_path):
    for old in (False, True):
        csv_path = write_progress(tmp_path / f"run_{old}" / "progress.csv", old=old)
        png = tmp_path / f"curves_{old}.png"
        assert lc.plot_run(csv_path, png) == png
        assert is_png(png)
        assert not list(tmp_path.glob(".*tmp*"))  # atomic write leaves nothing behind
    # a run folder works as well as its progress.csv; writing again replaces the file
    lc.plot_run(tmp_path / "run_False", png, title="again")
    assert is_png(png)


def test_curves_are_the_files_numbers_with_nan_rows_joined(tmp_path):
    csv_path = write_progress(tmp_path / "r" / "progress.csv", n=12, nan_rows=(3, 4, 9))
    cols = lc.read_progress(csv_path)
    fig = lc.figure_run(cols, "t")
    axes = fig.get_axes()
    length = axes[0].get_lines()[0]
    x, y = np.asarray(length.get_xdata()), np.asarray(length.get_ydata())
    assert x.size == 9 and np.all(np.isfinite(y))  # 12 iterations, 3 without a finished episode: skipped
    assert y[0] == pytest.approx(25 * 0.02) and y[-1] == pytest.approx(50 * 0.02)
    assert 4096 * 4 not in x  # iteration 4 (row 3) had no value
    # reward panel: the drawn terms, the all-zero one named instead
    terms_ax = axes[4]
    assert [ln.get_label() for ln in terms_ax.get_lines()] == ["r_fwd", "r_muscle", "r_qpos"]
    assert "r_exo" in terms_ax.get_legend().get_title().get_text()


def test_old_run_length_from_control_steps_and_missing_panels_say_so(tmp_path):
    cols = lc.read_progress(write_progress(tmp_path / "old" / "progress.csv", old=True, nan_rows=()))
    assert lc.episode_length_s(cols)[-1] == pytest.approx(50 * 0.02)
    fig = lc.figure_run(cols, "old")
    speed_ax = fig.get_axes()[2]
    assert not speed_ax.get_lines()
    assert "not in this progress.csv" in speed_ax.texts[0].get_text()


def test_all_nan_columns_draw_empty_panels_not_an_error(tmp_path):
    # the logger plots after every iteration: before any episode has finished every curve is NaN
    csv_path = write_progress(tmp_path / "r" / "progress.csv", n=2, nan_rows=(0, 1))
    assert is_png(lc.plot_run(csv_path, tmp_path / "x.png"))
    fig = lc.figure_run(lc.read_progress(csv_path), "t")
    assert all(not ax.get_lines() and ax.texts for ax in fig.get_axes())


def test_file_without_curve_columns_is_an_error(tmp_path):
    p = tmp_path / "progress.csv"
    p.write_text("global_step,charts/SPS\n4096,500\n")
    with pytest.raises(lc.LearningCurveError, match="none of the learning-curve columns"):
        lc.plot_run(p, tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def test_plot_runs_overlays_runs(tmp_path):
    a = write_progress(tmp_path / "a" / "progress.csv", seed=1)
    b = write_progress(tmp_path / "b" / "progress.csv", n=5, old=True, nan_rows=(1,), seed=2)
    png = lc.plot_runs([("new", a), ("old", b)], tmp_path / "both.png")
    assert is_png(png)
    fig = lc.figure_runs([("new", lc.read_progress(a)), ("old", lc.read_progress(b))], "t")
    length_ax = fig.get_axes()[0]
    assert [ln.get_label() for ln in length_ax.get_lines()] == ["new", "old"]
    assert len(fig.get_axes()[2].get_lines()) == 1  # speed: only the new run has it


def test_curves_cli_two_runs(tmp_path, capsys):
    write_progress(tmp_path / "quick" / "progress.csv", seed=3)
    write_progress(tmp_path / "paper" / "progress.csv", n=4, nan_rows=(), seed=4)
    out = tmp_path / "eval" / "curves.png"
    code = ev.main(["curves", str(tmp_path / "quick"), str(tmp_path / "paper" / "progress.csv"),
                    "--labels", "quick", "paper", "--out", str(out)])
    assert code == 0 and is_png(out)
    text = capsys.readouterr().out
    assert "quick: 12 iterations" in text and "paper: 4 iterations" in text
    assert "episode 0.50 -> 1.00 s" in text  # first/last finite episode length of the quick run
    assert f"wrote {out}" in text


@pytest.mark.parametrize("make,args,message", [
    (None, ["missing_dir"], "missing_dir: file not found"),
    ("empty_dir", ["empty_dir"], "run folder has no progress.csv"),
    ("no_step", ["no_step.csv"], "missing column 'global_step'"),
    ("header_only", ["header_only.csv"], "no data rows yet"),
    ("bad_cell", ["bad_cell.csv"], "column 'charts/episodic_return' has a non-numeric value 'abc'"),
    ("good", ["good", "--labels", "a", "b"], "2 label(s) for 1 run(s)"),
    ("good", ["good", "--out", "curves.jpg"], "must name a .png file"),
    (None, [], "give at least one run"),
])
def test_curves_cli_bad_input_is_one_line(tmp_path, capsys, monkeypatch, make, args, message):
    monkeypatch.chdir(tmp_path)
    if make == "empty_dir":
        (tmp_path / "empty_dir").mkdir()
    elif make == "no_step":
        (tmp_path / "no_step.csv").write_text("step,charts/episodic_return\n1,2\n")
    elif make == "header_only":
        (tmp_path / "header_only.csv").write_text("global_step,charts/episodic_return\n")
    elif make == "bad_cell":
        (tmp_path / "bad_cell.csv").write_text("global_step,charts/episodic_return\n1,abc\n")
    elif make == "good":
        write_progress(tmp_path / "good" / "progress.csv")
    code = ev.main(["curves", *args] + ([] if "--out" in args else ["--out", str(tmp_path / "c.png")]))
    err = capsys.readouterr().err
    assert code == 2
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "c.png").exists()


def test_read_progress_keeps_rows_before_a_cut_last_line(tmp_path):
    p = write_progress(tmp_path / "r" / "progress.csv", n=5, nan_rows=())
    with open(p, "a") as f:
        f.write("24576,6,512")  # a crash while writing the last row
    cols = lc.read_progress(p)
    assert len(cols["global_step"]) == 5 and math.isclose(cols["global_step"][-1], 4096 * 5)


def test_the_effort_phase_weights_apply_after_its_step(tmp_path, monkeypatch):
    """A recipe run's reward weights change at its effort phase (walk_checks.json records the step): the weighted
    per-step terms use the run's weights up to that step and the phase's after it."""
    import json

    path = write_progress(tmp_path / "stage1_run" / "progress.csv", nan_rows=())
    cols = lc.read_progress(path)
    (tmp_path / "stage1_run" / "walk_checks.json").write_text(json.dumps({"effort_phase_from_step": 4096 * 6}))
    monkeypatch.setattr(lc, "read_hyperparameters", lambda folder: {
        "exp_name": "stage1_gait", "weights": {"r_muscle": 0.5},
        "effort_phase_weights": {"r_muscle": 2.0, "r_fwd": 1.5}})
    info = lc.run_info(path)
    assert info.phase[0] == 4096 * 6 and info.phase[1]["r_muscle"] == 2.0 and info.phase[1]["r_qpos"] == 1.0
    assert "from 24,576 steps (the effort phase) r_muscle=2 r_fwd=1.5" in info.weights_from
    y = lc.per_step_terms(cols, info.weights, info.phase)["r_muscle"]
    raw = cols["episode/r_muscle"] / cols["charts/episodic_length"]
    before = cols["global_step"] <= 4096 * 6
    np.testing.assert_allclose(y[before], 0.5 * raw[before])
    np.testing.assert_allclose(y[~before], 2.0 * raw[~before])
    np.testing.assert_allclose(lc.per_step_terms(cols, info.weights)["r_muscle"], 0.5 * raw)  # no phase: one weight
    lc.plot_run(path, tmp_path / "one.png")  # the one-run figure's legend names both weights
    assert is_png(tmp_path / "one.png")
