"""Known-answer tests of evaluate.py's analysis library (synthetic signals, answers worked out by hand)."""

import math

import numpy as np
import pytest

import evaluate as ev


# --------------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------------
def hip_like(stride_s, fs_hz, amp_rad=0.35, second=0.08):
    """Hip flexion angle q = A cos(phi) + B cos(2 phi), phi advancing 2 pi per stride (strides may differ).

    Both terms peak at phi = 0, so peak flexion is exactly at every stride boundary. Returns (q, peaks)
    with peaks the sample indices of the true peaks (stride boundaries).
    """
    bounds = np.concatenate([[0.0], np.cumsum(stride_s)])
    t = np.arange(0.0, bounds[-1], 1.0 / fs_hz)
    k = np.clip(np.searchsorted(bounds, t, side="right") - 1, 0, len(stride_s) - 1)
    phi = 2 * np.pi * (k + (t - bounds[k]) / np.asarray(stride_s)[k])
    q = amp_rad * np.cos(phi) + second * np.cos(2 * phi)
    peaks = np.round(bounds[:-1] * fs_hz).astype(int)
    return q, peaks


def high_freq_rms(x, fs_hz, above_hz):
    """RMS of the part of x above `above_hz` (FFT mask)."""
    X = np.fft.rfft(x)
    X[np.fft.rfftfreq(len(x), 1.0 / fs_hz) < above_hz] = 0
    return float(np.fft.irfft(X, len(x)).std())


# --------------------------------------------------------------------------------------------------
# torque_power_metrics: tau = A sin(wt), q̇ = B sin(wt + phi)
# --------------------------------------------------------------------------------------------------
# P = AB sin(wt) sin(wt + phi) = (AB/2)(cos phi - cos(2wt + phi)). Over one gait period (two periods of
# the cos(2wt + phi) term) P > 0 where cos(theta) < cos(phi), theta = 2wt + phi, i.e. theta in (phi, 2pi - phi):
#   MPP = (AB/2)(1/2pi) * int_phi^{2pi-phi} (cos phi - cos theta) dtheta = (AB/2pi) [(pi - phi) cos phi + sin phi]
#   MNP = mean(P) - MPP = (AB/2) cos phi - MPP = (AB/2pi) [phi cos phi - sin phi]
#   tau_RMS = A / sqrt(2), tau_MAX = A
def mpp_closed(a, b, phi):
    return a * b / (2 * np.pi) * ((np.pi - phi) * np.cos(phi) + np.sin(phi))


def mnp_closed(a, b, phi):
    return a * b / (2 * np.pi) * (phi * np.cos(phi) - np.sin(phi))


@pytest.mark.parametrize("phi", [0.0, 0.4, np.pi / 2, 2.0, np.pi])
def test_torque_power_metrics_sinusoids_closed_form(phi):
    fs, period, a, b = 1000.0, 1.1, 12.0, 2.5
    w = 2 * np.pi / period
    t = np.arange(0, 12 * period, 1 / fs)
    tau = a * np.sin(w * t)
    dq = b * np.sin(w * t + phi)
    q = 0.4 * np.cos(w * t)  # peak flexion at t = k * period
    m = ev.torque_power_metrics(tau, dq, q, fs)
    assert m["n_cycles"] == 10  # peaks at 1.1, 2.2, ... 12.1 s (one on the first sample has no left side)
    assert m["cycle_s"] == pytest.approx(period, abs=2 / fs)
    assert m["tau_rms"] == pytest.approx(a / math.sqrt(2), rel=1e-3)
    assert m["tau_max"] == pytest.approx(a, rel=1e-4)
    assert m["mpp"] == pytest.approx(mpp_closed(a, b, phi), rel=2e-3, abs=2e-3)
    assert m["mnp"] == pytest.approx(mnp_closed(a, b, phi), rel=2e-3, abs=2e-3)
    assert m["mnp"] <= 0 <= m["mpp"]
    # identical cycles: no spread
    assert m["tau_rms_sd"] == pytest.approx(0.0, abs=1e-3)


def test_closed_forms_hand_values():
    # the worked-out special cases: in phase all power positive, quadrature balanced, antiphase all negative
    a, b = 10.0, 2.0
    assert mpp_closed(a, b, 0.0) == pytest.approx(a * b / 2) and mnp_closed(a, b, 0.0) == pytest.approx(0.0)
    assert mpp_closed(a, b, np.pi / 2) == pytest.approx(a * b / (2 * np.pi))
    assert mnp_closed(a, b, np.pi / 2) == pytest.approx(-a * b / (2 * np.pi))
    assert mpp_closed(a, b, np.pi) == pytest.approx(0.0, abs=1e-12)
    assert mnp_closed(a, b, np.pi) == pytest.approx(-a * b / 2)


def test_torque_power_metrics_at_control_rate():
    # at the device's 50 Hz the sampled metrics stay within 1 % of the closed forms
    fs, period, a, b, phi = 50.0, 1.08, 8.0, 3.0, 0.3
    w = 2 * np.pi / period
    t = np.arange(0, 30 * period, 1 / fs)
    m = ev.torque_power_metrics(a * np.sin(w * t), b * np.sin(w * t + phi), np.cos(w * t), fs)
    assert m["n_cycles"] >= 28
    assert m["tau_rms"] == pytest.approx(a / math.sqrt(2), rel=0.01)
    assert m["tau_max"] == pytest.approx(a, rel=0.01)
    assert m["mpp"] == pytest.approx(mpp_closed(a, b, phi), rel=0.01)
    assert m["mnp"] == pytest.approx(mnp_closed(a, b, phi), rel=0.05, abs=0.01)


def test_cycle_metrics_uses_all_samples_as_n():
    # one cycle of 4 samples with powers +4, -2, 0, +2 -> MPP = 6/4, MNP = -2/4
    tau = np.array([2.0, 1.0, 0.0, 1.0])
    dq = np.array([2.0, -2.0, 5.0, 2.0])
    per = ev.cycle_metrics(tau, dq, [(0, 4)])
    assert per["mpp"][0] == pytest.approx(1.5)
    assert per["mnp"][0] == pytest.approx(-0.5)
    assert per["tau_max"][0] == pytest.approx(2.0)
    assert per["tau_rms"][0] == pytest.approx(math.sqrt(6 / 4))
    assert per["peak_power_w"][0] == pytest.approx(4.0)


def test_torque_power_metrics_too_few_cycles_is_a_clear_error():
    fs = 50.0
    t = np.arange(0, 2.5, 1 / fs)  # two strides of 1.1 s -> one complete peak-to-peak cycle
    q = np.cos(2 * np.pi * t / 1.1)
    with pytest.raises(ev.EvaluationError, match=r"my_log.csv: only 1 complete gait cycle.*at least 3"):
        ev.torque_power_metrics(np.sin(t), np.cos(t), q, fs, min_cycles=3, source="my_log.csv")


# --------------------------------------------------------------------------------------------------
# phase_lag
# --------------------------------------------------------------------------------------------------
def smooth_noise(n, fs, cutoff_hz, seed):
    rng = np.random.default_rng(seed)
    x = rng.standard_normal(n)
    X = np.fft.rfft(x)
    X[np.fft.rfftfreq(n, 1 / fs) > cutoff_hz] = 0
    return np.fft.irfft(X, n)


@pytest.mark.parametrize("delay_s", [0.0, 0.04, 0.137, 0.31])
def test_phase_lag_recovers_known_delay_positive_when_signal_lags(delay_s):
    fs = 200.0
    n = 4000
    base = smooth_noise(n + 200, fs, 3.0, seed=1)
    shift = delay_s * fs  # fractional shifts by interpolation
    idx = np.arange(n) + 100
    ref = base[idx]
    sig = np.interp(idx - shift, np.arange(base.size), base)  # sig(t) = ref(t - delay)
    assert ev.phase_lag(ref, sig, fs) == pytest.approx(delay_s, abs=0.002)
    assert ev.phase_lag(sig, ref, fs) == pytest.approx(-delay_s, abs=0.002)  # leads -> negative


def test_phase_lag_periodic_gait_like_with_bounded_search():
    # exo torque lagging a hip-moment-like periodic waveform by 15 % of a 1.1 s cycle (165 ms)
    fs, period, lag = 50.0, 1.1, 0.165
    t = np.arange(0, 30, 1 / fs)

    def moment(tt):
        ph = 2 * np.pi * tt / period
        return np.sin(ph) + 0.4 * np.sin(2 * ph + 0.5)

    rng = np.random.default_rng(3)
    ref = moment(t) + 0.05 * rng.standard_normal(t.size)
    sig = 7.0 * moment(t - lag) + 0.3 * rng.standard_normal(t.size)  # scale does not matter
    assert ev.phase_lag(ref, sig, fs, max_lag_s=period / 2) == pytest.approx(lag, abs=0.006)


@pytest.mark.parametrize("noise", [0.0, 0.05, 0.3])
def test_phase_lag_periodic_without_max_lag_returns_the_smallest_lag(noise):
    # issue 12: two 0.9 Hz sines 0.15 s apart gave 9.04 s (eight periods plus the lag) before the rule
    fs, f, d = 50.0, 0.9, 0.15
    t = np.arange(0, 60, 1 / fs)
    rng = np.random.default_rng(5)
    ref = np.sin(2 * np.pi * f * t) + noise * rng.standard_normal(t.size)
    sig = np.sin(2 * np.pi * f * (t - d)) + noise * rng.standard_normal(t.size)
    assert ev.phase_lag(ref, sig, fs) == pytest.approx(d, abs=0.003)
    assert ev.phase_lag(sig, ref, fs) == pytest.approx(-d, abs=0.003)
    assert ev.dominant_period_samples(ref) / fs == pytest.approx(1 / f, rel=0.01)


def test_phase_lag_periodic_rule_wraps_to_within_half_a_period():
    fs, period = 50.0, 1.1
    t = np.arange(0, 40, 1 / fs)

    def gait(tt):  # strong second harmonic: the period is still the stride, not half of it
        ph = 2 * np.pi * tt / period
        return np.sin(ph) + 0.8 * np.sin(2 * ph + 0.5)

    assert ev.dominant_period_samples(gait(t)) / fs == pytest.approx(period, rel=0.01)
    assert ev.phase_lag(gait(t), gait(t - 0.40), fs) == pytest.approx(0.40, abs=0.004)
    # 0.75 s behind is 0.35 s ahead: the smallest lag is -0.35 s
    assert ev.phase_lag(gait(t), gait(t - 0.75), fs) == pytest.approx(0.75 - period, abs=0.004)
    # an explicit max_lag_s still rules
    assert ev.phase_lag(gait(t), gait(t - 0.40), fs, max_lag_s=0.2) == pytest.approx(0.2, abs=0.03)


def test_dominant_period_none_for_aperiodic_signals():
    fs = 200.0
    for seed in range(5):
        assert ev.dominant_period_samples(smooth_noise(4000, fs, 3.0, seed)) is None
    assert ev.dominant_period_samples(np.linspace(0, 1, 100)) is None  # a ramp does not repeat


def test_phase_lag_circular_on_cycle_normalised_curves():
    pct = np.linspace(0, 100, 100, endpoint=False)  # one period, 100 points
    ref = np.sin(2 * np.pi * pct / 100) + 0.3 * np.cos(4 * np.pi * pct / 100)
    sig = np.roll(ref, 12)  # lags by 12 % of the cycle
    assert ev.phase_lag(ref, sig, fs_hz=100, circular=True) == pytest.approx(0.12, abs=1e-6)
    assert ev.phase_lag(sig, ref, fs_hz=100, circular=True) == pytest.approx(-0.12, abs=1e-6)


def test_phase_lag_rejects_bad_input():
    with pytest.raises(ValueError, match="constant"):
        ev.phase_lag(np.ones(10), np.arange(10.0), 50.0)
    with pytest.raises(ValueError, match="equal length"):
        ev.phase_lag(np.ones(10), np.ones(11), 50.0)


# --------------------------------------------------------------------------------------------------
# segment_cycles
# --------------------------------------------------------------------------------------------------
def test_segment_cycles_recovers_strides_despite_noise():
    fs = 50.0
    rng = np.random.default_rng(7)
    strides = rng.uniform(0.95, 1.25, size=30)
    q, peaks = hip_like(strides, fs)
    noisy = q + np.radians(2.0) * rng.standard_normal(q.size)  # 2 deg encoder/fit noise
    cycles = ev.segment_cycles(noisy, fs)
    inner = peaks[1:]  # a peak on the very first sample has no left neighbour: not a detectable peak
    assert len(cycles) == len(inner) - 1
    starts = np.array([a for a, _ in cycles])
    stops = np.array([b for _, b in cycles])
    assert np.all(np.abs(starts - inner[:-1]) <= 2)  # within 40 ms of the true peak flexion
    assert np.all(np.abs(stops - inner[1:]) <= 2)
    assert np.all(starts[1:] == stops[:-1])  # consecutive cycles share their boundary peak
    assert np.allclose((stops - starts) / fs, strides[1:-1], atol=0.06)


def test_segment_cycles_drops_pause_and_ignores_noise_spikes():
    fs = 100.0
    # a 5 s stride (standing almost still, as at a pause) between regular 1.1 s strides
    q, peaks = hip_like([1.1] * 5 + [5.0] + [1.1] * 5, fs)
    q[[50, 250, 900]] += 0.3  # isolated spikes must not create peaks
    cycles = ev.segment_cycles(q, fs, max_cycle_s=2.0)
    durations = np.array([b - a for a, b in cycles]) / fs
    assert len(cycles) == 8  # peaks 1..10 bound 9 cycles; the 5 s one is dropped
    # the two peaks beside the slow stride move <= 50 ms (zero-phase smoothing of an asymmetric peak)
    assert np.allclose(durations, 1.1, atol=0.05)
    assert np.allclose(durations[[0, 1, 2, 5, 6, 7]], 1.1, atol=0.015)


def test_segment_cycles_short_signal_gives_no_cycle():
    assert ev.segment_cycles(np.cos(np.linspace(0, 3, 20)), 50.0) == []


def test_normalize_cycles_and_mean_sd():
    x = np.arange(30, dtype=float)
    curves = ev.normalize_cycles(x, [(0, 10), (10, 20)], n_points=11)
    assert curves.shape == (2, 11)
    assert np.allclose(curves[0], np.arange(0, 11))  # 100 % is the next cycle's first sample
    assert np.allclose(curves[1], np.arange(10, 21))
    mean, sd = ev.cycle_mean_sd(curves)
    assert np.allclose(mean, np.arange(5, 16))
    assert np.allclose(sd, np.std([0, 10], ddof=1))


# --------------------------------------------------------------------------------------------------
# one_euro_filter
# --------------------------------------------------------------------------------------------------
def test_one_euro_lag_and_jitter_on_noisy_sine():
    fs, f = 50.0, 0.9
    t = np.arange(0, 60, 1 / fs)
    clean = 2.3 * np.sin(2 * np.pi * f * t)  # hip-velocity-like, rad/s
    rng = np.random.default_rng(0)
    raw = clean + 0.15 * rng.standard_normal(t.size)
    out = ev.one_euro_filter(raw, fs)  # documented defaults
    # jitter: the part above 4 Hz (none of it is signal) is cut at least 2.5x
    assert high_freq_rms(out, fs, 4.0) < high_freq_rms(raw, fs, 4.0) / 2.5
    # lag: causal, so positive, but small (< 60 ms at this stride frequency); raw has none
    lag = ev.phase_lag(clean, out, fs, max_lag_s=0.5)
    assert 0.0 < lag < 0.060
    assert abs(ev.phase_lag(clean, raw, fs, max_lag_s=0.5)) < 0.005
    # amplitude preserved within 5 %
    assert out[200:].std() == pytest.approx(clean[200:].std(), rel=0.05)
    # the adaptive part is what buys the small lag: beta = 0 (fixed low-pass at min_cutoff) lags more
    fixed = ev.one_euro_filter(raw, fs, beta=0.0)
    assert ev.phase_lag(clean, fixed, fs, max_lag_s=0.5) > lag + 0.015


def test_one_euro_beta_zero_is_first_order_low_pass():
    fs, fc = 50.0, 2.0
    step = np.concatenate([[0.0], np.ones(50)])
    out = ev.one_euro_filter(step, fs, min_cutoff_hz=fc, beta=0.0)
    r = 2 * np.pi * fc / fs
    alpha = r / (1 + r)
    n = np.arange(1, 51)
    assert np.allclose(out[1:], 1 - (1 - alpha) ** n)
    assert np.allclose(ev.one_euro_filter(np.full(20, 3.2), fs), 3.2)  # constant stays constant


def test_one_euro_columns_and_bad_input():
    fs = 50.0
    x = np.stack([np.sin(np.arange(100) / 5), np.cos(np.arange(100) / 5)], axis=1)
    out = ev.one_euro_filter(x, fs)
    assert out.shape == x.shape
    assert np.allclose(out[:, 1], ev.one_euro_filter(x[:, 1], fs))
    with pytest.raises(ValueError, match="NaN"):
        ev.one_euro_filter(np.array([0.0, np.nan, 1.0]), fs)


def test_run_exo_policy_feeds_history_like_the_controller():
    # a "policy" that returns the newest dq_r and the previous step's own u_r: checks push order
    i_dq_r = ev.EXO_OBS_LAYOUT.index("dq_r_t")
    i_u_prev = ev.EXO_OBS_LAYOUT.index("u_r_t-1")
    seen = []

    def policy(obs):
        seen.append(obs.copy())
        return np.array([0.1 * obs[i_dq_r], -2.0])

    dq = np.array([1.0, 2.0, 3.0, 30.0])
    u = ev.run_exo_policy(policy, np.zeros(4), np.zeros(4), dq, np.zeros(4))
    assert np.allclose(u[:, 0], [0.1, 0.2, 0.3, 1.0]) and np.all(u[:, 1] == -1.0)  # clipped to [-1, 1]
    assert np.allclose([o[i_u_prev] for o in seen], [0.0, 0.1, 0.2, 0.3])  # last pushed action
