"""Known answer of `evaluate.py trial`'s power metrics through deploy_exo.py's own log writer (issue 13).

A 50 Hz log of clean sinusoids, written by ``deploy_exo.TickLog`` in its columns and number formats:
hip angle q = 22 deg sin(2 pi 0.9 t), velocity q̇ = dq/dt reported as the X8-25 does (whole deg/s),
commanded torque tau = 8 cos(2 pi 0.9 t + 0.5) N m. With a = 8 N m, b = 22 deg x 2 pi 0.9 Hz (rad/s) and
the torque leading the velocity by phi = 0.5 rad, per cycle (P = tau q̇):
    MPP = (ab / 2 pi) [(pi - phi) cos phi + sin phi] = 7.734 W,  MNP = (ab / 2 pi) [phi cos phi - sin phi] = -0.1123 W
MNP is small and depends on the phase as d MNP / d phi = -(ab / 2 pi) phi sin phi = -0.66 W/rad, so a filter
lag of a few ms moves it by tens of percent: that is what the test guards.
"""

import math

import numpy as np
import pytest

import deploy_exo
import evaluate as ev

FREQ_HZ = 0.9
AMP_RAD = math.radians(22.0)
TAU_AMP_NM = 8.0
PHI_RAD = 0.5
B_RAD_S = AMP_RAD * 2 * math.pi * FREQ_HZ
MPP_EXACT_W = TAU_AMP_NM * B_RAD_S / (2 * math.pi) * ((math.pi - PHI_RAD) * math.cos(PHI_RAD) + math.sin(PHI_RAD))
MNP_EXACT_W = TAU_AMP_NM * B_RAD_S / (2 * math.pi) * (PHI_RAD * math.cos(PHI_RAD) - math.sin(PHI_RAD))


def _default_cell(fmt):
    return 0 if fmt == "{:d}" else ("" if fmt == "{}" else math.nan)


def write_deploy_log(path, seconds=40.0, noise_rad_s=0.0, seed=0, source="device"):
    """The log deploy_exo.py would write for this motion: 1 s ramp, assist, last 0.5 s fade (``source``: the
    device, or a dry run)."""
    rng = np.random.default_rng(seed)
    names = [name for name, _, _ in deploy_exo.LOG_COLUMNS if name != "source"]  # TickLog adds the source
    formats = {name: fmt for name, fmt, _ in deploy_exo.LOG_COLUMNS}
    w = 2 * math.pi * FREQ_HZ
    path.parent.mkdir(parents=True, exist_ok=True)
    with deploy_exo.TickLog(path, source=source) as log:
        for k in range(int(round(seconds / deploy_exo.CONTROL_DT_S))):
            t = k * deploy_exo.CONTROL_DT_S
            state = "ramp" if t < 1.0 else ("fade" if t > seconds - 0.5 else "assist")
            dq = []
            for side_phase in (0.0, math.pi):  # left half a cycle later
                v = B_RAD_S * math.cos(w * t + side_phase) + noise_rad_s * rng.standard_normal()
                dq.append(math.radians(round(math.degrees(v))))  # the motor reports whole deg/s
            row = {name: _default_cell(formats[name]) for name in names}
            row.update(t_s=t, tick=k, state=state, fresh="RL",
                       q_r_rad=AMP_RAD * math.sin(w * t), q_l_rad=AMP_RAD * math.sin(w * t + math.pi),
                       dq_r_rad_s=dq[0], dq_l_rad_s=dq[1],
                       tau_r_nm=TAU_AMP_NM * math.cos(w * t + PHI_RAD),
                       tau_l_nm=TAU_AMP_NM * math.cos(w * t + math.pi + PHI_RAD),
                       period_ms=20.0, compute_ms=0.1)
            log.write(tuple(row[name] for name in names))
            assert log.error is None
    return path


def test_exact_values_of_the_known_answer():
    assert MPP_EXACT_W == pytest.approx(7.734, abs=5e-4)
    assert MNP_EXACT_W == pytest.approx(-0.1123, abs=5e-5)


def test_trial_reads_the_columns_deploy_exo_writes():
    written = {name for name, _, _ in deploy_exo.LOG_COLUMNS}
    assert set(ev.LOG_COLUMNS.values()) <= written


@pytest.mark.parametrize("noise_rad_s,seed", [(0.0, 0), (0.15, 1), (0.15, 2)])
def test_zero_phase_default_recovers_exact_power(tmp_path, noise_rad_s, seed):
    log = write_deploy_log(tmp_path / "10Nm.csv", noise_rad_s=noise_rad_s, seed=seed)
    assert ev.TrialArgs().velocity_filter == "zero-phase"
    res = ev.analyse_log(log, 10.0, ev.TrialArgs())
    per = res["r"]["per_cycle"]
    assert len(per["mpp"]) >= 30
    assert np.mean(per["tau_rms"]) == pytest.approx(TAU_AMP_NM / math.sqrt(2), rel=2e-3)
    assert np.mean(per["tau_max"]) == pytest.approx(TAU_AMP_NM, rel=2e-3)
    assert np.mean(per["mpp"]) == pytest.approx(MPP_EXACT_W, rel=0.01)
    assert np.mean(per["mnp"]) == pytest.approx(MNP_EXACT_W, rel=0.05)
    # every single cycle too; a cycle is 55.6 samples, so where its boundaries fall moves the few samples
    # of negative power by up to ~6 % even without noise
    assert np.all(np.abs(per["mpp"] / MPP_EXACT_W - 1) < (0.01 if noise_rad_s == 0 else 0.05))
    if noise_rad_s == 0:
        assert np.all(np.abs(per["mnp"] / MNP_EXACT_W - 1) < 0.08)


def test_causal_one_euro_is_biased_and_still_available(tmp_path):
    # why the default changed: the causal filter's lag costs ~13 % of MPP and triples MNP
    log = write_deploy_log(tmp_path / "10Nm.csv")
    per = ev.analyse_log(log, 10.0, ev.TrialArgs(velocity_filter="one-euro"))["r"]["per_cycle"]
    assert np.mean(per["mpp"]) < 0.9 * MPP_EXACT_W
    assert np.mean(per["mnp"]) < 2.0 * MNP_EXACT_W
    fb = ev.analyse_log(log, 10.0, ev.TrialArgs(velocity_filter="one-euro-zero-phase"))["r"]["per_cycle"]
    assert np.mean(fb["mpp"]) == pytest.approx(MPP_EXACT_W, rel=0.03)  # no lag left, a little amplitude lost
    raw = ev.analyse_log(log, 10.0, ev.TrialArgs(velocity_filter="none"))["r"]["per_cycle"]
    assert np.mean(raw["mpp"]) == pytest.approx(MPP_EXACT_W, rel=0.005)


def test_trial_table_names_the_velocity_filter(tmp_path):
    write_deploy_log(tmp_path / "LOGS" / "S1" / "10Nm.csv", seconds=12.0)
    for method, words in (("zero-phase", "Butterworth"), ("one-euro", "causal One Euro"),
                          ("one-euro-zero-phase", "forward and backward")):
        out = tmp_path / method
        assert ev.main(["trial", "--logs-dir", str(tmp_path / "LOGS"), "--out-dir", str(out),
                        "--velocity-filter", method]) == 0
        md = (out / "trial_table.md").read_text()
        assert "Velocity filter" in md and words in md
    assert "6 Hz" in (tmp_path / "zero-phase" / "trial_table.md").read_text()


def test_trial_rejects_bad_filter_settings(tmp_path, capsys):
    write_deploy_log(tmp_path / "LOGS" / "S1" / "10Nm.csv", seconds=8.0)
    code = ev.main(["trial", "--logs-dir", str(tmp_path / "LOGS"), "--out-dir", str(tmp_path / "o"),
                    "--zero-phase-cutoff-hz", "30"])
    assert code == 2
    err = capsys.readouterr().err
    assert "--zero-phase-cutoff-hz 30" in err and len(err.strip().splitlines()) == 1


def test_zero_phase_lowpass_has_no_lag_and_cuts_noise():
    fs = 50.0
    t = np.arange(0, 30, 1 / fs)
    clean = 2.3 * np.sin(2 * np.pi * 0.9 * t)
    raw = clean + 0.15 * np.random.default_rng(0).standard_normal(t.size)
    out = ev.zero_phase_lowpass(raw, fs)
    assert abs(ev.phase_lag(clean, out, fs, max_lag_s=0.5)) < 0.002
    assert out[50:-50].std() == pytest.approx(clean[50:-50].std(), rel=0.01)
    resid_raw, resid = raw - clean, out - clean
    assert resid.std() < resid_raw.std() / 1.8  # white noise above 6 Hz (of 25) removed
    assert np.allclose(ev.zero_phase_lowpass(np.full(20, 1.5), fs), 1.5)
    assert ev.zero_phase_lowpass(np.arange(4.0), fs).shape == (4,)  # short runs still filter
    with pytest.raises(ValueError, match="cutoff"):
        ev.zero_phase_lowpass(raw, fs, cutoff_hz=25.0)
