"""End-to-end tests of `evaluate.py trial` and `evaluate.py dataset` on small synthetic files in tmp_path.

Nothing of the Georgia Tech dataset is used: the trials below are generated in its layout.
"""

import csv
import json
import math

import numpy as np
import pytest
from PIL import Image

import evaluate as ev
from smat_env import EXO_OBS_DIM, EXO_OBS_LAYOUT, ExoPolicy


# --------------------------------------------------------------------------------------------------
# Synthetic data
# --------------------------------------------------------------------------------------------------
def gait_phase(t, stride_s):
    """Gait phase (rad) advancing 2 pi per stride; 0 = peak hip flexion."""
    return 2 * np.pi * t / stride_s


def hip_angle(phi):
    return 0.35 * np.cos(phi) + 0.08 * np.cos(2 * phi) + 0.1  # rad, peak flexion at phi = 0


def hip_velocity(phi, stride_s):
    w = 2 * np.pi / stride_s
    return -w * (0.35 * np.sin(phi) + 0.16 * np.sin(2 * phi))  # rad/s


def write_csv(path, header, columns):
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for row in zip(*columns):
            w.writerow([f"{v:.6g}" if isinstance(v, float) else v for v in row])


# commanded torque = -0.8 * limit * sin(phi), roughly in phase with the hip velocity (assistive):
# tau_RMS = 0.8 L / sqrt 2, tau_MAX = 0.8 L
TORQUE_AMP_FRAC = 0.8


def write_log(path, limit_nm, seconds=24.0, stride_s=1.1, seed=0, drop=None, state_fn=None):
    """A deploy_exo.py-style 50 Hz log: 1 s 'ramp', then 'assist', the last 0.5 s 'fade'."""
    rng = np.random.default_rng(seed)
    t = np.arange(0, seconds, ev.CONTROL_DT_S)
    phi_r = gait_phase(t, stride_s)
    phi_l = phi_r + np.pi
    state = np.where(t < 1.0, "ramp", np.where(t > seconds - 0.5, "fade", "assist"))
    if state_fn is not None:
        state = state_fn(t, state)
    cols = {
        ev.LOG_COLUMNS["t_s"]: t,
        ev.LOG_COLUMNS["q_r"]: hip_angle(phi_r) + 0.002 * rng.standard_normal(t.size),
        ev.LOG_COLUMNS["q_l"]: hip_angle(phi_l) + 0.002 * rng.standard_normal(t.size),
        ev.LOG_COLUMNS["dq_r"]: hip_velocity(phi_r, stride_s) + 0.1 * rng.standard_normal(t.size),
        ev.LOG_COLUMNS["dq_l"]: hip_velocity(phi_l, stride_s) + 0.1 * rng.standard_normal(t.size),
        ev.LOG_COLUMNS["tau_r"]: -TORQUE_AMP_FRAC * limit_nm * np.sin(phi_r),
        ev.LOG_COLUMNS["tau_l"]: -TORQUE_AMP_FRAC * limit_nm * np.sin(phi_l),
        ev.LOG_COLUMNS["state"]: state,
        "u_r": np.sin(phi_r),  # extra columns are ignored
    }
    names = [n for n in cols if n != drop]
    write_csv(path, names, [list(cols[n]) for n in names])
    return path


def make_logs(root, subjects=("S1", "S2"), limits=(0, 10, 15)):
    for i, s in enumerate(subjects):
        for j, lim in enumerate(limits):
            write_log(root / s / f"{lim}Nm.csv", lim, stride_s=1.05 + 0.05 * i, seed=10 * i + j)
    return root


def velocity_policy(gain):
    """An exo policy whose output is u = gain * dq (newest sample, per side), by hand-made weights.

    Tiny first- and second-layer weights keep both tanh layers linear (error < 1e-3), the last layer
    undoes their scale. Normaliser: mean 0, var 1.
    """
    eps = 0.01
    w0 = np.zeros((128, EXO_OBS_DIM))
    w0[0, EXO_OBS_LAYOUT.index("dq_r_t")] = eps
    w0[1, EXO_OBS_LAYOUT.index("dq_l_t")] = eps
    w1 = np.zeros((64, 128))
    w1[0, 0] = w1[1, 1] = eps
    w2 = np.zeros((2, 64))
    w2[0, 0] = w2[1, 1] = gain / eps**2
    weights = [(w0, np.zeros(128)), (w1, np.zeros(64)), (w2, np.zeros(2))]
    return ExoPolicy(weights, np.zeros(EXO_OBS_DIM), np.ones(EXO_OBS_DIM), obs_eps=0.0, stage=4, source="hand-made")


GT_STRIDE_S = {0.6: 1.4, 1.2: 1.1, 1.8: 0.95}
GT_LAG_S = 0.15  # the biological moment leads the (velocity-shaped) exo torque by this much
GT_GAIN = 0.2


def write_gt_trial(root, subject, speed, seconds=10.0, named=True, drop_column=None, skip_file=None, trial=None):
    """One synthetic trial in the Georgia Tech 2024 layout, 200 Hz, degrees and N m/kg.

    Hip moment = 0.8 * dq(t + GT_LAG_S) / max|dq| (N m/kg), i.e. a velocity-shaped moment leading the
    velocity by GT_LAG_S, so a policy with torque proportional to velocity lags it by exactly GT_LAG_S.
    """
    stride = GT_STRIDE_S[speed]
    trial = trial or f"normal_walk_1_{str(speed).replace('.', '-')}_on"
    d = root / subject / trial
    t = np.arange(0, seconds, 1 / 200.0)
    phi_r = gait_phase(t, stride) + 0.3
    phi_l = phi_r + np.pi
    peak_dq = np.abs(hip_velocity(np.linspace(0, 2 * np.pi, 10000), stride)).max()
    lead = 2 * np.pi * GT_LAG_S / stride  # the phase by which the moment leads the velocity
    files = {
        "angle_filt": {"time": t, "hip_flexion_r": np.degrees(hip_angle(phi_r)),
                       "hip_flexion_l": np.degrees(hip_angle(phi_l)), "knee_angle_r": np.zeros(t.size)},
        "velocity": {"time": t, "hip_flexion_r_velocity": np.degrees(hip_velocity(phi_r, stride)),
                     "hip_flexion_l_velocity": np.degrees(hip_velocity(phi_l, stride))},
        "moment_filt_bio": {"time": t,
                            "hip_flexion_r_moment": 0.8 * hip_velocity(phi_r + lead, stride) / peak_dq,
                            "hip_flexion_l_moment": 0.8 * hip_velocity(phi_l + lead, stride) / peak_dq},
    }
    for stem, cols in files.items():
        if stem == skip_file:
            continue
        names = [n for n in cols if n != drop_column]
        fname = f"{subject}_{trial}_{stem}.csv" if named else f"{stem}.csv"
        write_csv(d / fname, names, [list(cols[n]) for n in names])
    return d


def make_gt(root, subjects=("AB01", "AB02")):
    for i, s in enumerate(subjects):
        for speed in GT_STRIDE_S:
            write_gt_trial(root, s, speed, named=(i == 0))  # both file namings
    write_gt_trial(root, "AB01", 1.2, trial="normal_walk_1_shuffle")  # no speed in the name: skipped
    write_gt_trial(root, "AB01", 1.2, trial="normal_walk_1_2-5_on")  # a speed not asked for: skipped
    write_gt_trial(root, "AB01", 1.2, trial="stairs_1_up")  # not matching the trial glob: ignored
    return root


def expected_peaks(speed, limit):
    stride = GT_STRIDE_S[speed]
    dq = hip_velocity(np.linspace(0, 2 * np.pi, 20000), stride)
    return limit * GT_GAIN * np.abs(dq).max(), limit * GT_GAIN * (dq**2).max()


def png_size(path):
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        return im.format, im.size


# --------------------------------------------------------------------------------------------------
# trial
# --------------------------------------------------------------------------------------------------
def test_trial_end_to_end(tmp_path, capsys):
    logs = make_logs(tmp_path / "LOGS")
    out = tmp_path / "out"
    assert ev.main(["trial", "--logs-dir", str(logs), "--out-dir", str(out)]) == 0
    numbers = json.loads((out / "trial_metrics.json").read_text())
    assert set(numbers["subjects"]) == {"S1", "S2"}
    assert set(numbers["conditions"]) == {"0", "10", "15"}
    for lim in (10, 15):
        for s in ("S1", "S2"):
            rec = numbers["subjects"][s][str(lim)]["right"]
            # ~21 s assisting at ~1.1 s strides -> about 18 cycles
            assert rec["n_cycles"] >= 15
            # torque metrics do not depend on the velocity filter: closed forms of 0.8 L sin(phi)
            assert rec["tau_rms"] == pytest.approx(TORQUE_AMP_FRAC * lim / math.sqrt(2), rel=0.01)
            assert rec["tau_max"] == pytest.approx(TORQUE_AMP_FRAC * lim, rel=0.01)
            assert rec["mpp"] > 0 > rec["mnp"]
        g = numbers["conditions"][str(lim)]["right"]
        assert g["tau_rms"]["n"] == 2 and g["tau_rms"]["sd"] is not None
    zero = numbers["subjects"]["S1"]["0"]["right"]
    assert zero["tau_rms"] == 0 and zero["mpp"] == 0 and zero["mnp"] == 0
    # MPP scales with the torque limit (same kinematics): 15/10
    m10 = numbers["conditions"]["10"]["right"]["mpp"]["mean"]
    m15 = numbers["conditions"]["15"]["right"]["mpp"]["mean"]
    assert m15 / m10 == pytest.approx(1.5, rel=0.05)
    prof = numbers["conditions"]["10"]["profiles_right"]
    assert len(prof["gait_cycle_pct"]) == ev.N_CYCLE_POINTS
    assert max(prof["hip_angle_deg"]["mean"]) == pytest.approx(np.degrees(0.53), abs=1.0)  # peak flexion at 0 %
    assert np.argmax(prof["hip_angle_deg"]["mean"]) in (0, 100)
    assert numbers["log_columns"] == ev.LOG_COLUMNS

    md = (out / "trial_table.md").read_text()
    assert "Table IV" in md and "| S1 |" in md and "Mean ± SD" in md
    assert "6.12" in md and "13.6 ± 2.5" in md and "23.8 ± 4.3" in md  # the paper's values beside ours
    assert "9.9–11.6" in md  # Lim et al. 2019
    assert "has no 0 N·m condition" in md
    assert format(ev.PAPER_TABLE_IV[15.0]["S1"]["mpp"], ".2f") in md

    fmt, size = png_size(out / "trial_fig7.png")
    assert fmt == "PNG"
    assert size == (round(ev.FIG7_SIZE_IN[0] * ev.FIG_DPI), round(ev.FIG7_SIZE_IN[1] * ev.FIG_DPI))
    printed = capsys.readouterr().out
    assert "wrote" in printed and "trial: [1/6] S1 0 N·m" in printed  # progress per log
    assert not list(out.glob(".*tmp"))  # atomic writes leave no tmp files


def test_trial_figure_shows_what_its_title_says(tmp_path):
    logs = make_logs(tmp_path / "LOGS", subjects=("S1",), limits=(10,))
    result = ev.analyse_trials(ev.discover_logs(logs, []), ev.TrialArgs())
    fig = ev.trial_figure(result)
    title = fig._suptitle.get_text()
    assert "hip angle" in title and "torque" in title and "power" in title and "gait cycle" in title
    axes = fig.get_axes()
    assert [ax.get_ylabel() for ax in axes] == ["Right hip angle (deg)", "Exo torque (N·m)", "Power (W)"]
    assert axes[-1].get_xlabel() == ev.CYCLE_XLABEL and "%" in axes[-1].get_xlabel()
    assert axes[0].get_legend() is not None and "10 N·m" in axes[0].get_legend().get_texts()[0].get_text()
    mean_torque = [ln for ln in axes[1].get_lines() if ln.get_label().startswith("10 N·m")][0]
    assert np.max(mean_torque.get_ydata()) == pytest.approx(8.0, rel=0.02)  # 0.8 x 10 N m


def test_trial_explicit_log_arguments_and_parts(tmp_path):
    a = write_log(tmp_path / "a.csv", 10, seed=1)
    b = write_log(tmp_path / "b.csv", 10, seed=2)
    c = write_log(tmp_path / "c.csv", 15, seed=3)
    out = tmp_path / "out"
    code = ev.main(["trial", "--log", f"S7:10:{a}", "--log", f"S7:10Nm:{b}", "--log", f"S7:15:{c}",
                    "--out-dir", str(out)])
    assert code == 0
    numbers = json.loads((out / "trial_metrics.json").read_text())
    rec = numbers["subjects"]["S7"]["10"]
    assert len(rec["files"]) == 2  # two files pooled into one subject/condition
    single = ev.analyse_log(a, 10.0, ev.TrialArgs())
    assert rec["right"]["n_cycles"] == 2 * len(single["r"]["per_cycle"]["mpp"])


def test_trial_only_assist_ticks_count(tmp_path):
    # 'paused' for 6 s in the middle: no cycle may span it, and fewer cycles remain
    def pause(t, state):
        return np.where((t > 8) & (t < 14), "paused", state)

    full = ev.analyse_log(write_log(tmp_path / "full.csv", 10, seed=4), 10.0, ev.TrialArgs())
    cut = ev.analyse_log(write_log(tmp_path / "cut.csv", 10, seed=4, state_fn=pause), 10.0, ev.TrialArgs())
    n_full, n_cut = len(full["r"]["cycle_s"]), len(cut["r"]["cycle_s"])
    assert n_cut <= n_full - 5
    assert np.all(cut["r"]["cycle_s"] < 1.3)
    assert cut["n_runs"] == 2


# --- bad input ------------------------------------------------------------------------------------
def test_trial_missing_column_names_file_and_column(tmp_path, capsys):
    bad = write_log(tmp_path / "LOGS" / "S1" / "10Nm.csv", 10, drop=ev.LOG_COLUMNS["dq_r"])
    with pytest.raises(ev.EvaluationError, match=r"10Nm\.csv: missing column\(s\) 'dq_r_rad_s'"):
        ev.run_trial(ev.TrialArgs(logs_dir=tmp_path / "LOGS", out_dir=tmp_path / "out"))
    # through the CLI: one clear line, exit code 2, nothing written
    assert ev.main(["trial", "--logs-dir", str(tmp_path / "LOGS"), "--out-dir", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "error:" in err and str(bad) in err and "dq_r_rad_s" in err
    assert not (tmp_path / "out").exists()


def test_trial_too_few_cycles(tmp_path):
    short = write_log(tmp_path / "LOGS" / "S1" / "10Nm.csv", 10, seconds=4.0)
    with pytest.raises(ev.EvaluationError, match=r"10Nm\.csv: only \d complete gait cycle.*at least 3") as exc:
        ev.run_trial(ev.TrialArgs(logs_dir=tmp_path / "LOGS", out_dir=tmp_path / "out"))
    assert str(short) in str(exc.value)


def test_trial_no_assist_ticks(tmp_path):
    path = write_log(tmp_path / "x.csv", 10, state_fn=lambda t, s: np.full(t.size, "fault"))
    with pytest.raises(ev.EvaluationError, match=r"x\.csv: no ticks in state \['assist'\]"):
        ev.analyse_log(path, 10.0, ev.TrialArgs())


def test_trial_unknown_layouts(tmp_path):
    flat = tmp_path / "flat"
    write_log(flat / "S1_10Nm.csv", 10)
    with pytest.raises(ev.EvaluationError, match=r"S1_10Nm\.csv: unknown log layout.*LOGS/<subject>/<limit>Nm\.csv"):
        ev.discover_logs(flat, [])
    badname = tmp_path / "badname"
    write_log(badname / "S1" / "assist_high.csv", 10)
    with pytest.raises(ev.EvaluationError, match=r"assist_high\.csv: unknown log layout - cannot read the condition"):
        ev.discover_logs(badname, [])
    with pytest.raises(ev.EvaluationError, match="expected SUBJECT:LIMIT_NM:PATH"):
        ev.discover_logs(None, ["S1-10-path.csv"])
    with pytest.raises(ev.EvaluationError, match="cannot read a torque limit"):
        ev.discover_logs(None, ["S1:high:x.csv"])
    with pytest.raises(ev.EvaluationError, match="no deployment logs given"):
        ev.discover_logs(None, [])
    (tmp_path / "empty" / "S1").mkdir(parents=True)
    with pytest.raises(ev.EvaluationError, match="no deployment logs found"):
        ev.discover_logs(tmp_path / "empty", [])


def test_trial_non_numeric_cell(tmp_path):
    path = write_log(tmp_path / "x.csv", 10)
    lines = path.read_text().splitlines()
    cells = lines[5].split(",")
    cells[1] = "abc"
    lines[5] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ev.EvaluationError, match=r"x\.csv, line 6: column 'q_r_rad' has a non-numeric value 'abc'"):
        ev.analyse_log(path, 10.0, ev.TrialArgs())


# --------------------------------------------------------------------------------------------------
# dataset
# --------------------------------------------------------------------------------------------------
@pytest.fixture
def policy_path(tmp_path):
    path = tmp_path / "exo_policy.npz"
    velocity_policy(GT_GAIN).save(path)
    return path


def test_dataset_end_to_end_known_peaks_and_lag(tmp_path, policy_path):
    root = make_gt(tmp_path / "GT")
    out = tmp_path / "out"
    assert ev.main(["dataset", "--root", str(root), "--policy", str(policy_path), "--out-dir", str(out)]) == 0
    numbers = json.loads((out / "dataset_metrics.json").read_text())
    assert set(numbers["speeds"]) == {"0.6", "1.2", "1.8"}
    assert numbers["settings"]["limit"] == 15.0
    assert sorted(s.split(":")[0].split("/")[-1] for s in numbers["skipped"]) == ["normal_walk_1_2-5_on",
                                                                               "normal_walk_1_shuffle"]
    for speed, stride in GT_STRIDE_S.items():
        rec = numbers["speeds"][f"{speed:g}"]
        assert rec["n_subjects"] == 2 and rec["n_trials"] == 2
        peak_tau, peak_p = expected_peaks(speed, 15.0)
        g = rec["right"]
        assert g["peak_torque_nm"]["mean"] == pytest.approx(peak_tau, rel=0.02)
        assert g["peak_power_w"]["mean"] == pytest.approx(peak_p, rel=0.04)
        assert g["lag_s"]["mean"] == pytest.approx(GT_LAG_S, abs=0.004)  # exo torque lags the moment
        assert g["lag_pct"]["mean"] == pytest.approx(100 * GT_LAG_S / stride, abs=1.0)
        assert g["cycle_s"]["mean"] == pytest.approx(stride, abs=0.01)
        assert rec["left"]["lag_s"]["mean"] == pytest.approx(GT_LAG_S, abs=0.004)
        prof = rec["profiles_right"]
        assert len(prof["torque_nm"]["mean"]) == ev.N_CYCLE_POINTS
        assert len(prof["power_w"]["subjects"]) == 2
    md = (out / "dataset_table.md").read_text()
    assert "Fig. 6" in md and "11.6–12.3" in md and "38–67" in md and "9–20" in md and "156–210" in md
    assert "| 1.2 | 2 | 2 |" in md
    fmt, size = png_size(out / "dataset_fig6.png")
    assert fmt == "PNG"
    assert size == (round(ev.FIG6_SIZE_IN[0] * ev.FIG_DPI), round(ev.FIG6_SIZE_IN[1] * ev.FIG_DPI))


def test_dataset_power_uses_the_velocity_in_step_with_the_torque(tmp_path, policy_path):
    # tau = L g q̇ from the same tick's q̇, so P = L g q̇^2 >= 0: MNP is exactly 0 and MPP is L g mean(q̇^2).
    # A filter's lag between the q̇ in P and the q̇ the policy saw would make P negative near every
    # velocity zero crossing (issue 13); the dataset job applies none.
    root = tmp_path / "GT"
    write_gt_trial(root, "AB01", 1.2, seconds=12.0)
    out = tmp_path / "out"
    assert ev.main(["dataset", "--root", str(root), "--policy", str(policy_path), "--out-dir", str(out)]) == 0
    g = json.loads((out / "dataset_metrics.json").read_text())["speeds"]["1.2"]["right"]
    w = 2 * np.pi / GT_STRIDE_S[1.2]
    mean_dq2 = w**2 * (0.35**2 + 0.16**2) / 2  # q̇ = -w (0.35 sin phi + 0.16 sin 2 phi)
    assert g["mnp"]["mean"] == pytest.approx(0.0, abs=1e-6)
    assert g["mpp"]["mean"] == pytest.approx(15.0 * GT_GAIN * mean_dq2, rel=0.02)


def test_dataset_figure_labels(tmp_path, policy_path):
    root = tmp_path / "GT"
    for speed in (0.6, 1.8):
        write_gt_trial(root, "AB01", speed)
    result = ev.analyse_dataset(ev.DatasetArgs(root=root, policy=policy_path, speeds_m_s=(0.6, 1.8)))
    fig = ev.dataset_figure(result)
    title = fig._suptitle.get_text()
    assert "exo torque" in title and "biological" in title and "power" in title and "speed" in title
    ax_t, ax_p = fig.get_axes()
    assert ax_t.get_ylabel() == "Hip torque (N·m)" and ax_p.get_ylabel() == "Exo power (W)"
    assert ax_p.get_xlabel() == ev.CYCLE_XLABEL
    styles = {ln.get_linestyle() for ln in ax_t.get_lines() if ln.get_label().startswith(("0.6", "1.8"))}
    assert styles == {"-", "--"}  # solid exo, dashed biological
    # the dashed biological curve is scaled to the exo peak
    bio = [ln for ln in ax_t.get_lines() if ln.get_label() == "0.6 m/s biological (scaled)"][0]
    exo_mean = result["speeds"]["0.6"]["profiles_right"]["torque_nm"]["mean"]
    assert np.abs(bio.get_ydata()).max() == pytest.approx(np.abs(exo_mean).max(), rel=1e-6)


def test_dataset_moment_sign_flips_the_biological_moment(tmp_path, policy_path):
    root = tmp_path / "GT"
    write_gt_trial(root, "AB01", 1.2)
    res = {sign: ev.analyse_dataset(ev.DatasetArgs(root=root, policy=policy_path, speeds_m_s=(1.2,), moment_sign=sign))
           for sign in (1, -1)}
    prof = {sign: r["speeds"]["1.2"]["profiles_right"] for sign, r in res.items()}
    assert np.allclose(prof[-1]["moment_bio"]["mean"], -prof[1]["moment_bio"]["mean"])
    assert np.allclose(prof[-1]["torque_nm"]["mean"], prof[1]["torque_nm"]["mean"])  # the exo is unchanged
    lags = {sign: r["speeds"]["1.2"]["right"]["lag_s"]["mean"] for sign, r in res.items()}
    assert lags[1] == pytest.approx(GT_LAG_S, abs=0.004)
    assert abs(lags[-1] - lags[1]) > 0.3  # an extension-positive file read as flexion-positive: far off


def test_dataset_runs_the_policy_like_the_controller(tmp_path, policy_path):
    # the torque in the analysis equals û x limit from ExoObsHistory-fed ExoPolicy, tick by tick
    d = write_gt_trial(tmp_path / "GT", "AB01", 1.2)
    data = ev.load_gt_trial(dict(folder=d, subject="AB01", trial=d.name, speed_m_s=1.2))
    assert np.allclose(np.diff(data["t_s"]), ev.CONTROL_DT_S)
    u = ev.run_exo_policy(ExoPolicy.load(policy_path), data["q_r"], data["q_l"], data["dq_r"], data["dq_l"])
    assert np.allclose(u[:, 0], GT_GAIN * data["dq_r"], atol=2e-3)


# --- bad input ------------------------------------------------------------------------------------
def test_dataset_missing_column(tmp_path, policy_path):
    root = tmp_path / "GT"
    write_gt_trial(root, "AB01", 1.2, drop_column="hip_flexion_l_velocity")
    with pytest.raises(ev.EvaluationError, match=r"AB01_normal_walk_1_1-2_on_velocity\.csv: missing column\(s\) "
                                                 r"'hip_flexion_l_velocity'"):
        ev.analyse_dataset(ev.DatasetArgs(root=root, policy=policy_path))


def test_dataset_missing_file(tmp_path, policy_path):
    root = tmp_path / "GT"
    write_gt_trial(root, "AB01", 1.2, skip_file="velocity")
    with pytest.raises(ev.EvaluationError, match=r"normal_walk_1_1-2_on: missing the 'velocity' file"):
        ev.analyse_dataset(ev.DatasetArgs(root=root, policy=policy_path))


def test_dataset_too_few_cycles_and_skip_bad(tmp_path, policy_path):
    root = tmp_path / "GT"
    write_gt_trial(root, "AB01", 1.2, seconds=3.0)
    write_gt_trial(root, "AB02", 1.2)
    with pytest.raises(ev.EvaluationError, match=r"AB01_normal_walk_1_1-2_on_angle_filt\.csv: only \d complete gait "
                                                 r"cycle.*at least 3"):
        ev.analyse_dataset(ev.DatasetArgs(root=root, policy=policy_path))
    result = ev.analyse_dataset(ev.DatasetArgs(root=root, policy=policy_path, skip_bad_trials=True))
    assert result["speeds"]["1.2"]["subjects"] == ["AB02"] and len(result["failed"]) == 1


def test_dataset_unknown_layouts(tmp_path, policy_path):
    # trial files straight under ROOT/<trial>/ (no subject level)
    flat = tmp_path / "flat"
    d = write_gt_trial(tmp_path / "tmp", "AB01", 1.2, named=False)
    (flat / d.name).mkdir(parents=True)
    for f in d.iterdir():
        (flat / d.name / f.name).write_bytes(f.read_bytes())
    with pytest.raises(ev.EvaluationError, match=r"unknown dataset layout.*ROOT/<subject>/<trial>/"):
        ev.discover_gt_trials(flat, "normal_walk_*", (1.2,))
    # nothing recognisable at all
    (tmp_path / "junk" / "AB01").mkdir(parents=True)
    (tmp_path / "junk" / "AB01" / "notes.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ev.EvaluationError, match=r"junk: unknown dataset layout - no angle_filt\.csv files found"):
        ev.discover_gt_trials(tmp_path / "junk", "normal_walk_*", (1.2,))
    # trials exist but none at the requested speeds
    with pytest.raises(ev.EvaluationError, match=r"no trial folder matches 'normal_walk_\*' with a speed in \[0\.6\]"):
        ev.discover_gt_trials(tmp_path / "tmp", "normal_walk_*", (0.6,))
    # a bad policy path is named
    with pytest.raises(ev.EvaluationError, match=r"missing\.npz: cannot load the exo policy"):
        ev.analyse_dataset(ev.DatasetArgs(root=tmp_path / "tmp", policy=tmp_path / "missing.npz"))
