"""The gait analysis behind evaluate.py, in NumPy and SciPy only: filters, gait-cycle segmentation,
torque and power metrics, phase lag, cycle statistics and the exo policy run over recorded hip states.

Nothing here needs MuJoCo, gymnasium or torch (the one project import is exo_device.contract, NumPy only), so
device logs and open data can be analysed on any machine, and the functions tested on signals of known
answer. ``evaluate.py`` builds its subcommands on these and re-exports them (``from evaluate import
phase_lag`` keeps working). Every function documents its units and its definition.

* filters: ``zero_phase_lowpass`` (offline, no lag), ``one_euro_filter`` (causal, Casiez et al. 2012),
  ``one_euro_zero_phase``; ``apply_velocity_filter`` picks one by its ``VELOCITY_FILTERS`` name
* gait cycles: ``segment_cycles`` (peak hip flexion to the next), ``heel_strike_cycles`` (from simulated
  foot contact) and ``toe_off_pcts``, ``normalize_cycles`` (0-100 %), ``cycle_mean_sd``, ``require_cycles``,
  ``contiguous_runs``
* torque and power: ``cycle_metrics``, ``torque_power_metrics`` (tau_RMS, tau_MAX, MPP, MNP; Table IV),
  ``pooled_cycle_summary``
* phase lag: ``phase_lag`` (with its search rule), ``dominant_period_samples``
* statistics: ``stats``, ``group_profiles``, ``pearson_r``, ``finite_mean``
* ``run_exo_policy``: the exo actor tick by tick over recorded hip states, as the deployed controller
"""

from __future__ import annotations

import math
from typing import Any, Callable, Optional, Sequence

import numpy as np
from scipy import signal as sps

from exo_device.contract import CONTROL_DT_S, ExoObsHistory


class EvaluationError(ValueError):
    """Bad input for an analysis: the message names the file (or signal) and the problem."""


# ==================================================================================================
# Filters
# ==================================================================================================
# One Euro defaults, chosen for 50 Hz hip velocity: on a synthetic hip velocity (0.9 Hz stride, peak
# ~2.3 rad/s, white noise 0.15 rad/s) they cut the jitter above 4 Hz about 3x with ~40 ms lag and no
# loss of amplitude; a fixed 2 Hz low-pass (beta = 0) lags ~70 ms.
ONE_EURO_MIN_CUTOFF_HZ = 2.0
ONE_EURO_BETA = 0.3  # Hz of extra cutoff per unit of |dx/dt| (per rad/s^2 for a velocity signal)
ONE_EURO_D_CUTOFF_HZ = 1.0  # cutoff of the derivative's own low-pass (Casiez et al.'s default)

# Zero-phase low-pass for offline velocity (the `trial` default): a 2nd-order Butterworth run forward and
# backward. 6 Hz is the usual cutoff for walking kinematics (Winter, Biomechanics and Motor Control of Human
# Movement): the gait's harmonics below it pass (gain 0.9995 at a 0.9 Hz stride), and no phase shift means
# the power tau * dq keeps its sign pattern (see VELOCITY_FILTERS).
ZERO_PHASE_CUTOFF_HZ = 6.0
ZERO_PHASE_ORDER = 2  # per pass; forward + backward gives a 4th-order magnitude, -6 dB at the cutoff

# How `trial` filters the logged hip velocity before P = tau * dq. Measured on the known answer of
# tests/test_evaluate_trial_filter.py (deploy_exo.TickLog log, 50 Hz, 40 s, hip 22 deg sin(2 pi 0.9 t), torque
# 8 cos(2 pi 0.9 t + 0.5) N m, velocity in whole deg/s; exact MPP 7.734 W, MNP -0.1123 W), mean of 34 cycles:
#   zero-phase           MPP 7.729 W (-0.1 %), MNP -0.1121 W (-0.2 %)
#   one-euro-zero-phase  MPP 7.594 W (-1.8 %), MNP -0.1262 W (+12 %: the adaptive cutoff bends the waveform)
#   one-euro (causal)    MPP 6.754 W (-13 %),  MNP -0.3496 W (x3.1: ~40 ms of lag)
# With 0.15 rad/s white noise added (seeds 1, 2): zero-phase MNP +0.7 / +3.9 %, unfiltered +7 / +10 %.
VELOCITY_FILTERS = {
    "zero-phase": "2nd-order Butterworth low-pass run forward and backward (no phase shift)",
    "one-euro-zero-phase": "One Euro filter run forward, then backward over its output (no net lag)",
    "one-euro": "causal One Euro filter, as a real-time controller would see it (lags ~40 ms at a 0.9 Hz stride)",
    "none": "the logged velocity unfiltered",
}


def _smoothing_factor(cutoff_hz: float, fs_hz: float) -> float:
    # exponential smoothing factor of a first-order low-pass: alpha = 1 / (1 + tau / T_e)
    r = 2.0 * math.pi * cutoff_hz / fs_hz
    return r / (r + 1.0)


def one_euro_filter(x: np.ndarray, fs_hz: float, min_cutoff_hz: float = ONE_EURO_MIN_CUTOFF_HZ,
                    beta: float = ONE_EURO_BETA, d_cutoff_hz: float = ONE_EURO_D_CUTOFF_HZ) -> np.ndarray:
    """One Euro filter (Casiez, Roussel & Vogel, CHI 2012): a first-order low-pass whose cutoff adapts.

    For each sample x_i (uniform rate fs_hz, Hz): the derivative d_i = (x_i - x_{i-1}) * fs_hz is low-passed
    at ``d_cutoff_hz``, giving d̂_i; the cutoff is f_c = ``min_cutoff_hz`` + ``beta`` * |d̂_i| (Hz) and
    x̂_i = x̂_{i-1} + alpha(f_c) (x_i - x̂_{i-1}) with alpha(f) = 1 / (1 + fs_hz / (2 pi f)). Slow signals are
    smoothed hard (low jitter), fast ones followed closely (low lag). Causal, like the real-time filter;
    starts at x̂_0 = x_0, d̂_0 = 0. Units of the output = units of ``x``; ``beta`` is in Hz per unit of
    dx/dt. ``x`` is 1-D, or 2-D with time along axis 0 (each column filtered independently).
    Defaults: ``ONE_EURO_MIN_CUTOFF_HZ`` = 2.0, ``ONE_EURO_BETA`` = 0.3, ``ONE_EURO_D_CUTOFF_HZ`` = 1.0.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 2:
        return np.stack([one_euro_filter(c, fs_hz, min_cutoff_hz, beta, d_cutoff_hz) for c in x.T], axis=1)
    if x.ndim != 1:
        raise ValueError(f"one_euro_filter: expected a 1-D or 2-D array, got shape {x.shape}")
    if not (fs_hz > 0 and min_cutoff_hz > 0 and d_cutoff_hz > 0 and beta >= 0):
        raise ValueError("one_euro_filter: need fs_hz, min_cutoff_hz, d_cutoff_hz > 0 and beta >= 0")
    if x.size == 0:
        return x.copy()
    if not np.all(np.isfinite(x)):
        raise ValueError("one_euro_filter: the signal contains NaN or inf")
    out = np.empty_like(x)
    a_d = _smoothing_factor(d_cutoff_hz, fs_hz)
    two_pi_over_fs = 2.0 * math.pi / fs_hz
    xs = x.tolist()  # plain floats: this loop is the hot path
    x_prev = x_hat = xs[0]
    dx_hat = 0.0
    out[0] = x_hat
    for i in range(1, len(xs)):
        xi = xs[i]
        dx_hat += a_d * ((xi - x_prev) * fs_hz - dx_hat)
        r = two_pi_over_fs * (min_cutoff_hz + beta * abs(dx_hat))
        x_hat += r / (r + 1.0) * (xi - x_hat)
        x_prev = xi
        out[i] = x_hat
    return out


def zero_phase_lowpass(x: np.ndarray, fs_hz: float, cutoff_hz: float = ZERO_PHASE_CUTOFF_HZ,
                       order: int = ZERO_PHASE_ORDER) -> np.ndarray:
    """Zero-phase low-pass: an ``order``-th order Butterworth at ``cutoff_hz`` (Hz) run forward and backward
    (``scipy.signal.sosfiltfilt``, odd extension at the ends), so nothing is delayed; the magnitude is the
    filter's squared (-6 dB at ``cutoff_hz``). Offline only: the backward pass needs the future. ``x`` is
    1-D, or 2-D with time along axis 0; output units = input units. Signals shorter than 2 samples are
    returned as they are; short ones get a shorter end extension.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.ndim not in (1, 2):
        raise ValueError(f"zero_phase_lowpass: expected a 1-D or 2-D array, got shape {x.shape}")
    if not (fs_hz > 0 and 0 < cutoff_hz < 0.5 * fs_hz and order >= 1):
        raise ValueError(f"zero_phase_lowpass: need 0 < cutoff_hz ({cutoff_hz}) < fs_hz / 2 ({0.5 * fs_hz}) "
                         f"and order >= 1")
    if not np.all(np.isfinite(x)):
        raise ValueError("zero_phase_lowpass: the signal contains NaN or inf")
    if x.shape[0] < 2:
        return x.copy()
    sos = sps.butter(order, cutoff_hz, fs=fs_hz, output="sos")
    padlen = min(3 * (2 * len(sos) + 1), x.shape[0] - 1)  # scipy's default, shortened for short runs
    return sps.sosfiltfilt(sos, x, axis=0, padlen=padlen)


def one_euro_zero_phase(x: np.ndarray, fs_hz: float, min_cutoff_hz: float = ONE_EURO_MIN_CUTOFF_HZ,
                        beta: float = ONE_EURO_BETA, d_cutoff_hz: float = ONE_EURO_D_CUTOFF_HZ) -> np.ndarray:
    """``one_euro_filter`` run forward, then backward over its output: the lags of the two passes cancel
    (no net delay), the smoothing applies twice. Being adaptive (non-linear), it still bends a sinusoid
    a little: see ``VELOCITY_FILTERS`` for what that does to MPP/MNP. Same arguments and units."""
    x = np.asarray(x, dtype=np.float64)
    forward = one_euro_filter(x, fs_hz, min_cutoff_hz, beta, d_cutoff_hz)
    return one_euro_filter(forward[::-1], fs_hz, min_cutoff_hz, beta, d_cutoff_hz)[::-1].copy()


def apply_velocity_filter(dq: np.ndarray, fs_hz: float, method: str, *,
                          zero_phase_cutoff_hz: float = ZERO_PHASE_CUTOFF_HZ,
                          one_euro_min_cutoff_hz: float = ONE_EURO_MIN_CUTOFF_HZ, one_euro_beta: float = ONE_EURO_BETA,
                          one_euro_d_cutoff_hz: float = ONE_EURO_D_CUTOFF_HZ) -> np.ndarray:
    """A hip velocity ``dq`` (rad/s, sampled at ``fs_hz`` Hz) filtered by the ``VELOCITY_FILTERS`` entry
    ``method``, with that filter's settings (cutoffs in Hz, ``one_euro_beta`` in Hz s^2/rad); ``none``
    returns a copy. An unknown ``method`` raises EvaluationError naming the choices."""
    if method == "zero-phase":
        return zero_phase_lowpass(dq, fs_hz, zero_phase_cutoff_hz)
    if method in ("one-euro", "one-euro-zero-phase"):
        fn = one_euro_filter if method == "one-euro" else one_euro_zero_phase
        return fn(dq, fs_hz, one_euro_min_cutoff_hz, one_euro_beta, one_euro_d_cutoff_hz)
    if method == "none":
        return np.asarray(dq, dtype=np.float64).copy()
    raise EvaluationError(f"--velocity-filter {method!r}: choose one of {', '.join(VELOCITY_FILTERS)}")


# ==================================================================================================
# Gait cycles
# ==================================================================================================
N_CYCLE_POINTS = 101  # 0, 1, ..., 100 % of the gait cycle
SIM_CONTACT_BW = 0.05  # a foot is on the ground above 5 % body weight (touch sensors, foot + toes)
SIM_CYCLE_S = (0.6, 2.0)  # a heel strike to the next outside this is not a stride (s)


def segment_cycles(hip_angle: np.ndarray, fs_hz: float, *, min_cycle_s: float = 0.5, max_cycle_s: float = 3.0,
                   smooth_hz: float = 4.0, min_prominence_frac: float = 0.3) -> list[tuple[int, int]]:
    """Gait cycles from one peak hip flexion to the next, as (start, stop) sample-index pairs.

    ``hip_angle`` is the hip flexion angle (any unit, flexion positive) sampled at ``fs_hz`` (Hz). Peaks
    are found on a zero-phase low-passed copy (2nd-order Butterworth at ``smooth_hz``: noise makes no
    extra peaks and moves none in time; only a strongly asymmetric peak shifts, by tens of ms), at least
    ``min_cycle_s`` apart and standing out by at least ``min_prominence_frac`` of the signal's 5-95 %
    range. A peak on the first or last sample is not detected (no neighbour on one side). ``start`` is
    the sample of one peak, ``stop`` the sample of the next: the cycle's samples are ``x[start:stop]``
    (n = stop - start) and ``x[stop]`` is the next cycle's first sample. Cycles shorter than
    ``min_cycle_s`` or longer than ``max_cycle_s`` (s; pauses, dropouts) are left out, so consecutive
    pairs need not touch. Returns [] if none is found.
    """
    x = np.asarray(hip_angle, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"segment_cycles: expected a 1-D hip angle, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("segment_cycles: the hip angle contains NaN or inf")
    min_dist = max(1, int(round(min_cycle_s * fs_hz)))
    if x.size < 2 * min_dist or x.size < 16:
        return []
    if smooth_hz < 0.5 * fs_hz:
        sos = sps.butter(2, smooth_hz, fs=fs_hz, output="sos")
        x = sps.sosfiltfilt(sos, x)
    span = float(np.percentile(x, 95) - np.percentile(x, 5))
    if span <= 0:
        return []
    peaks, _ = sps.find_peaks(x, distance=min_dist, prominence=min_prominence_frac * span)
    return [(int(a), int(b)) for a, b in zip(peaks[:-1], peaks[1:])
            if min_cycle_s * fs_hz <= b - a <= max_cycle_s * fs_hz]


def require_cycles(cycles: Sequence[tuple[int, int]], min_cycles: int, source: str, what: str = "") -> None:
    """Raise EvaluationError naming ``source`` if fewer than ``min_cycles`` complete cycles were found."""
    if len(cycles) < min_cycles:
        raise EvaluationError(
            f"{source}: only {len(cycles)} complete gait cycle(s) (peak hip flexion to the next){what}; "
            f"need at least {min_cycles} - is the recording long enough and the hip angle a walking pattern?")


def normalize_cycles(x: np.ndarray, cycles: Sequence[tuple[int, int]], n_points: int = N_CYCLE_POINTS) -> np.ndarray:
    """Each cycle of ``x`` resampled to ``n_points`` from 0 to 100 % of the cycle: array (n_cycles, n_points).

    Sample ``start + k`` sits at 100 k / (stop - start) %; 100 % is ``x[stop]`` (the next cycle's first
    sample; the last available sample is held if ``stop`` is past the end). Linear interpolation.
    """
    x = np.asarray(x, dtype=np.float64)
    pct = np.linspace(0.0, 100.0, n_points)
    out = np.empty((len(cycles), n_points))
    for i, (a, b) in enumerate(cycles):
        if not 0 <= a < b <= len(x):
            raise ValueError(f"normalize_cycles: cycle ({a}, {b}) is outside a signal of {len(x)} samples")
        k = np.arange(a, min(b, len(x) - 1) + 1)
        out[i] = np.interp(pct, 100.0 * (k - a) / (b - a), x[k])
    return out


def cycle_mean_sd(curves: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and sample SD (ddof = 1; zeros for a single curve) over axis 0 of (n_curves, n_points) curves."""
    curves = np.atleast_2d(np.asarray(curves, dtype=np.float64))
    if curves.shape[0] == 0:
        raise ValueError("cycle_mean_sd: no curves")
    sd = curves.std(axis=0, ddof=1) if curves.shape[0] > 1 else np.zeros(curves.shape[1])
    return curves.mean(axis=0), sd


def heel_strike_cycles(foot_bw: np.ndarray, episode: np.ndarray, threshold_bw: float = SIM_CONTACT_BW,
                       cycle_s: tuple[float, float] = SIM_CYCLE_S) -> list[tuple[int, int, int]]:
    """Gait cycles of one foot from simulated contact forces: (start, stop, toe_off) sample indices.

    ``foot_bw``: the foot's ground contact force (body weights) and ``episode`` the episode index, per
    control step (``CONTROL_DT_S``, 50 Hz), as ``evaluate.simulate`` records them.

    A heel strike is the first sample of contact (force > ``threshold_bw`` body weights) after at least
    0.1 s in the air; a cycle runs from one heel strike to the next within the same episode, lasting
    ``cycle_s`` (s); toe-off is the first sample of the cycle's last flight phase.
    """
    contact = np.asarray(foot_bw) > threshold_bw
    min_air = int(round(0.1 / CONTROL_DT_S))
    strikes = [i for i in range(min_air, len(contact))
               if contact[i] and not contact[i - min_air:i].any() and episode[i - min_air] == episode[i]]
    cycles = []
    for a, b in zip(strikes, strikes[1:]):
        if episode[a] != episode[b] or not cycle_s[0] <= (b - a) * CONTROL_DT_S <= cycle_s[1]:
            continue
        air = np.flatnonzero(~contact[a:b])
        if air.size:
            cycles.append((a, b, a + int(air[0])))
    return cycles


def toe_off_pcts(cycles: list[tuple[int, int, int]]) -> list[float]:
    """Toe-off of each (start, stop, toe_off) cycle in % of the cycle."""
    return [100.0 * (t - a) / (b - a) for a, b, t in cycles]


def contiguous_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index ranges where ``mask`` is True."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    edges = np.flatnonzero(np.diff(m.astype(np.int8)))
    return [(int(a), int(b)) for a, b in zip(edges[0::2], edges[1::2])]


# ==================================================================================================
# Torque and power (paper Sec. II-E, Table IV)
# ==================================================================================================
def cycle_metrics(torque_nm: np.ndarray, velocity_rad_s: np.ndarray,
                  cycles: Sequence[tuple[int, int]]) -> dict[str, np.ndarray]:
    """Per-cycle torque and power metrics (arrays of length n_cycles); see ``torque_power_metrics``.

    Keys ``tau_rms tau_max mpp mnp`` as defined there, ``peak_power_w`` (max of tau * q̇ in the cycle, W)
    and ``n`` (samples in the cycle). ``cycles`` are (start, stop) pairs; a cycle is ``x[start:stop]``.
    """
    tau = np.asarray(torque_nm, dtype=np.float64)
    dq = np.asarray(velocity_rad_s, dtype=np.float64)
    if tau.shape != dq.shape or tau.ndim != 1:
        raise ValueError(f"torque and velocity must be 1-D of equal length, got {tau.shape} and {dq.shape}")
    keys = ("tau_rms", "tau_max", "mpp", "mnp", "peak_power_w", "n")
    out = {k: np.empty(len(cycles)) for k in keys}
    for i, (a, b) in enumerate(cycles):
        t, p = tau[a:b], tau[a:b] * dq[a:b]
        if t.size == 0 or not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
            raise ValueError(f"cycle ({a}, {b}) is empty or has NaN/inf torque or velocity")
        out["tau_rms"][i] = math.sqrt(float(np.mean(t * t)))
        out["tau_max"][i] = float(np.max(np.abs(t)))
        out["mpp"][i] = float(np.sum(p[p > 0])) / p.size  # (1/n) sum over tau q̇ > 0, n = all samples
        out["mnp"][i] = float(np.sum(p[p < 0])) / p.size
        out["peak_power_w"][i] = float(np.max(p))
        out["n"][i] = p.size
    return out


def torque_power_metrics(torque_nm: np.ndarray, velocity_rad_s: np.ndarray, hip_angle: np.ndarray, fs_hz: float,
                         *, cycles: Optional[Sequence[tuple[int, int]]] = None, min_cycles: int = 1,
                         source: str = "signal", **segment_kw: Any) -> dict[str, float]:
    """The paper's exo torque and power metrics (Sec. II-E, Table IV), averaged over gait cycles.

    Inputs share one uniform time base at ``fs_hz`` (Hz): joint torque ``torque_nm`` (N m) and angular
    velocity ``velocity_rad_s`` (rad/s; pass it already filtered, e.g. by ``one_euro_filter``, as the
    paper does) of the same hip, and its flexion angle ``hip_angle`` used to cut cycles at peak flexion
    (``segment_cycles(hip_angle, fs_hz, **segment_kw)``; or give ``cycles`` directly). Per cycle of n
    samples, with power P_i = tau_i q̇_i (W):

    * ``tau_rms`` = sqrt((1/n) sum tau_i^2)  (N m)
    * ``tau_max`` = max |tau_i|  (N m, the paper's "mean peak torque" once averaged)
    * ``mpp`` = (1/n) sum_{P_i > 0} P_i  (W, mean positive power)
    * ``mnp`` = (1/n) sum_{P_i < 0} P_i  (W, mean negative power, <= 0)

    Returns their means over cycles, their SDs over cycles (``<name>_sd``), ``n_cycles`` and the mean
    cycle duration ``cycle_s`` (s). Raises EvaluationError naming ``source`` if fewer than ``min_cycles``.
    """
    if cycles is None:
        cycles = segment_cycles(hip_angle, fs_hz, **segment_kw)
    require_cycles(cycles, max(1, min_cycles), source)
    per = cycle_metrics(torque_nm, velocity_rad_s, cycles)
    out: dict[str, float] = {}
    for k in ("tau_rms", "tau_max", "mpp", "mnp"):
        out[k] = float(np.mean(per[k]))
    for k in ("tau_rms", "tau_max", "mpp", "mnp"):
        out[f"{k}_sd"] = float(np.std(per[k], ddof=1)) if len(cycles) > 1 else 0.0
    out["n_cycles"] = len(cycles)
    out["cycle_s"] = float(np.mean([b - a for a, b in cycles])) / fs_hz
    return out


def pooled_cycle_summary(per_cycle_list: list[dict[str, np.ndarray]], cycle_s: list[np.ndarray]) -> dict[str, float]:
    """The cycles of several recordings pooled: means over all their cycles of ``tau_rms tau_max mpp mnp``
    (``cycle_metrics`` of each), their SDs (``<name>_sd``, ddof = 1; 0 for one cycle), ``n_cycles`` and the
    mean cycle duration ``cycle_s`` (s, from each recording's per-cycle durations in ``cycle_s``)."""
    per = {k: np.concatenate([p[k] for p in per_cycle_list]) for k in ("tau_rms", "tau_max", "mpp", "mnp")}
    out = {k: float(v.mean()) for k, v in per.items()}
    out.update({f"{k}_sd": float(v.std(ddof=1)) if v.size > 1 else 0.0 for k, v in per.items()})
    out["n_cycles"] = int(per["tau_rms"].size)
    out["cycle_s"] = float(np.concatenate(cycle_s).mean())
    return out


# ==================================================================================================
# Phase lag
# ==================================================================================================
PERIODIC_MIN_AUTOCORR = 0.5  # phase_lag: a reference repeating this well (autocorrelation) counts as periodic


def dominant_period_samples(x: np.ndarray) -> Optional[float]:
    """The repeat period of ``x`` in samples, or None if it does not repeat within half its length.

    The period is the lag T of the first peak of the normalised autocorrelation rho(k) (mean over the
    N - k overlapping samples, rho(0) = 1) after rho first falls below zero, provided rho(T) >=
    ``PERIODIC_MIN_AUTOCORR`` (0.5) and T <= N/2; refined below one sample by a parabola. Among peaks of
    nearly equal height (within 0.1 of the highest past the first zero), the shortest lag wins, so a
    periodic signal gives its period, not a multiple of it. Smooth noise repeats far less (rho < 0.5).
    """
    x = np.asarray(x, dtype=np.float64)
    x = x - x.mean()
    n = x.size
    if n < 8 or not np.any(x):
        return None
    k = np.arange(n // 2 + 1)
    ac = sps.correlate(x, x, mode="full", method="auto")[n - 1:n - 1 + k.size] / (n - k)
    rho = ac / ac[0]
    below = np.flatnonzero(rho < 0)
    if below.size == 0:
        return None
    start = int(below[0])
    peaks, _ = sps.find_peaks(rho[start:])
    if peaks.size == 0:
        return None
    peaks += start
    best = float(rho[peaks].max())
    if best < PERIODIC_MIN_AUTOCORR:
        return None
    i = int(peaks[np.flatnonzero(rho[peaks] >= best - 0.1)[0]])
    y0, y1, y2 = rho[i - 1], rho[i], rho[i + 1]
    den = y0 - 2.0 * y1 + y2
    return float(i + (0.5 * (y0 - y2) / den if den < 0 else 0.0))


def phase_lag(reference: np.ndarray, signal: np.ndarray, fs_hz: float, *, max_lag_s: Optional[float] = None,
              circular: bool = False) -> float:
    """Delay (s) of ``signal`` behind ``reference`` by cross-correlation; positive when ``signal`` lags.

    The lag is the shift k maximising c(k) = 1/(N - |k|) sum_n (s[n + k] - s̄)(r[n] - r̄), the mean over
    the N - |k| overlapping samples, so s(t) = r(t - d) gives +d; refined below one sample by a parabola
    through the peak and its neighbours. Search range (the rule):

    * ``max_lag_s`` given: |k| <= ``max_lag_s`` * fs_hz (and <= N/2).
    * not given, and the reference is periodic (``dominant_period_samples``: it repeats with period T,
      autocorrelation >= 0.5, within half the record): |k| <= T/2, so the result is the smallest lag,
      within half a period either way. A lag between periodic signals is only defined modulo the period;
      the smallest one is what "how far behind" means (two 0.9 Hz sines 0.15 s apart give 0.15 s, not
      0.15 s plus whole periods).
    * otherwise: |k| <= N/2 (at least half the samples overlap).

    ``circular=True`` treats both inputs as exactly one period (e.g. gait-cycle-normalised mean curves;
    with ``fs_hz`` = points per cycle the result is the lag as a fraction of the cycle); the lag is then
    within half of that period. Inputs: 1-D, equal length, any units (the scale of either does not matter).
    """
    r = np.asarray(reference, dtype=np.float64)
    s = np.asarray(signal, dtype=np.float64)
    if r.ndim != 1 or r.shape != s.shape or r.size < 3:
        raise ValueError(f"phase_lag: need two 1-D signals of equal length >= 3, got {r.shape} and {s.shape}")
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(s))):
        raise ValueError("phase_lag: the signals contain NaN or inf")
    if max_lag_s is not None and not max_lag_s > 0:
        raise ValueError(f"phase_lag: max_lag_s = {max_lag_s} must be > 0 s")
    r, s = r - r.mean(), s - s.mean()
    if not (np.any(r) and np.any(s)):
        raise ValueError("phase_lag: a constant signal has no lag")
    n = r.size
    if circular:
        c = np.fft.irfft(np.fft.rfft(s) * np.conj(np.fft.rfft(r)), n=n)  # c[k] = sum_n s[n+k] r[n] (mod n)
        lags = np.arange(n)
        lags[lags > n // 2] -= n
        order = np.argsort(lags)
        c, lags = c[order], lags[order]
    else:
        lags = sps.correlation_lags(n, n, mode="full")
        # divide by the overlap (unbiased estimate): the raw sum shrinks with |k| and would pull the peak
        # of a periodic signal towards zero lag; keep at least half the samples overlapping
        c = sps.correlate(s, r, mode="full", method="auto") / (n - np.abs(lags))
        keep = np.abs(lags) <= n // 2
        c, lags = c[keep], lags[keep]
        if max_lag_s is None:
            period = dominant_period_samples(r)
            if period is not None:
                # one sample of slack so a lag of exactly half a period is still inside
                keep = np.abs(lags) <= 0.5 * period + 1.0
                c, lags = c[keep], lags[keep]
    if max_lag_s is not None:
        keep = np.abs(lags) <= max_lag_s * fs_hz
        if not np.any(keep):
            raise ValueError(f"phase_lag: max_lag_s = {max_lag_s} s is shorter than one sample")
        c, lags = c[keep], lags[keep]
    i = int(np.argmax(c))
    shift = float(lags[i])
    if 0 < i < len(c) - 1:
        y0, y1, y2 = c[i - 1], c[i], c[i + 1]
        den = y0 - 2.0 * y1 + y2
        if den < 0:
            shift += 0.5 * (y0 - y2) / den
    return shift / fs_hz


# ==================================================================================================
# Statistics over cycles and subjects
# ==================================================================================================
def stats(values: Sequence[float]) -> dict[str, Optional[float]]:
    """Mean, sample SD (ddof = 1, as the paper's Table IV), min, max and count of finite values."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return dict(mean=None, sd=None, min=None, max=None, n=0)
    return dict(mean=float(v.mean()), sd=float(v.std(ddof=1)) if v.size > 1 else None,
                min=float(v.min()), max=float(v.max()), n=int(v.size))


def finite_mean(values: Sequence[float]) -> float:
    """Mean of the finite values (NaN when there are none)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else math.nan


def pearson_r(x: np.ndarray, y: np.ndarray) -> Optional[float]:
    """Pearson correlation, None when either curve is constant (undefined)."""
    if np.std(x) == 0 or np.std(y) == 0:
        return None
    return float(np.corrcoef(x, y)[0, 1])


def group_profiles(subject_curves: list[dict[str, np.ndarray]], names: Sequence[str]) -> dict[str, Any]:
    """Group profile per signal: mean and SD over subject means (over cycles if only one subject).

    ``subject_curves``: per subject, signal name -> its (n_cycles, N_CYCLE_POINTS) cycle-normalised curves.
    Returns ``gait_cycle_pct`` and per name in ``names`` {``mean``, ``sd``, ``subjects``: each subject's mean}.
    """
    prof: dict[str, Any] = {"gait_cycle_pct": np.linspace(0, 100, N_CYCLE_POINTS)}
    for name in names:
        if len(subject_curves) > 1:
            mean, sd = cycle_mean_sd(np.stack([c[name].mean(axis=0) for c in subject_curves]))
        else:
            mean, sd = cycle_mean_sd(subject_curves[0][name])
        prof[name] = dict(mean=mean, sd=sd, subjects=[c[name].mean(axis=0) for c in subject_curves])
    return prof


# ==================================================================================================
# The exo policy over recorded hip states
# ==================================================================================================
def run_exo_policy(policy: Callable[[np.ndarray], np.ndarray], q_r: np.ndarray, q_l: np.ndarray,
                   dq_r: np.ndarray, dq_l: np.ndarray) -> np.ndarray:
    """Run the exo actor over recorded hip states, one control tick per sample, as the deployed controller.

    Inputs: hip flexion angles (rad) and velocities (rad/s) of both sides sampled at the control rate
    (``CONTROL_DT_S``, 50 Hz). At every tick: ``ExoObsHistory.push_state`` -> ``observation()`` -> policy
    -> ``push_action`` (the history starts filled with the first state and zero actions, as
    ``ExoObsHistory.reset``). Returns the normalised commands û (N, 2) = [û_r, û_l] in [-1, 1]; torque is
    û × limit (N m). No hardware shaping (ramp, rate limit) is applied: this is the policy's own output.
    """
    states = np.stack([np.asarray(v, dtype=np.float64) for v in (q_r, q_l, dq_r, dq_l)], axis=1)
    if states.ndim != 2 or states.shape[0] == 0 or not np.all(np.isfinite(states)):
        raise ValueError("run_exo_policy: need equal-length, finite, non-empty hip states")
    hist = ExoObsHistory()
    hist.reset(*states[0])
    u = np.empty((states.shape[0], 2))
    for i, st in enumerate(states):
        hist.push_state(*st)
        a = np.clip(np.asarray(policy(hist.observation()), dtype=np.float64).reshape(2), -1.0, 1.0)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"run_exo_policy: the policy returned NaN/inf at tick {i}")
        hist.push_action(a[0], a[1])
        u[i] = a
    return u
