"""The device effect: conditions rolled out side by side over N deterministic episodes, measured in steady
state, every figure with a 95 % bootstrap interval over episodes (``evaluate.py effect``).

A *condition* is a human checkpoint, an exo policy (the human checkpoint's own pi_e, another checkpoint's, or
none), a torque limit tau_max, the fraction of the commanded torque applied, and optionally the time at which
the device is switched off (the fault case). Written ``LABEL=HUMAN[,exo=PATH|none][,tau=NM][,scale=X][,cut=S]``
(``parse_condition``). Every condition runs the same episodes: seeds ``seed``, ``seed`` + 1, ... (reference-state
starts), ``seconds`` long, the env's slow-walking and pose-error terminations off, so that only a fall (pelvis
below ``StageConfig.fall_height_m``, 0.70 m) ends one early.

Steady state: a leg's gait cycles (heel strike to heel strike) that start at or after ``STEADY_START_S`` and
end at least ``FALL_GUARD_S`` before the episode's fall, if it fell. An episode's numbers are means over the
samples of its steady right-leg cycles (activation, speed, power, torque) or over its steady cycles (the
cycle-mean command, both legs). Each figure is the mean over episodes; its interval resamples episodes with
replacement (``BOOTSTRAP_RESAMPLES`` times, percentile 95 %, a fixed RNG seed: two runs give the same numbers).
A % change against a baseline condition resamples both conditions' episodes independently.

The paper's activation figure (Sec. III-B, Fig. 4: -10.1 %) is the mean over the four right hip muscles
(iliopsoas, gluteus maximus, rectus femoris, hamstrings) of each muscle's % change of mean activation.

Metabolic cost (``smat.metabolics``, Umberger 2010 and Bhargava 2004) comes from the muscle states read in the same
steps (``run_episode`` records them; no extra simulation) over the same steady window: per condition the net rate
(W/kg), cost of transport (J/kg/m), per muscle and muscle group, and their changes against the baseline and the
controls (``add_metabolics``), bootstrapped as above from their own seeded stream, so that every other figure is
the same with or without them. ``measure_energetics`` reports one checkpoint's gait in energy terms
(``evaluate.py energetics``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from exo_device.contract import CONTROL_DT_S
from smat import metabolics
from smat.gait_analysis import N_CYCLE_POINTS, EvaluationError, heel_strike_cycles, normalize_cycles, segment_cycles
from smat.rollouts import SIM_HIP_MUSCLES, CheckpointPolicy, assistance_peaks, positive_power_fraction, simulate

STEADY_START_S = 2.0  # the first 2 s (the start from the reference pose) are not steady walking
FALL_GUARD_S = 1.0  # a cycle ending less than this before a fall touches the fall: left out
SPEED_BAND_M_S = (1.10, 1.40)  # v* = 1.25 m/s +- 0.15
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0
CONFIDENCE = 0.95
CUT_GUARD_S = 1.0  # the fault case: steady state starts this long after the device is switched off
RIGHT_HIP_FOUR = tuple(f"{m}_r" for m in SIM_HIP_MUSCLES)
HIP_EIGHT = tuple(f"{m}_{s}" for s in "rl" for m in SIM_HIP_MUSCLES)
LEFT_HIP_FOUR = tuple(f"{m}_l" for m in SIM_HIP_MUSCLES)
# The device effect on other muscle groups than the paper's right hip four, the same statistic (mean of per-muscle
# % changes): the human is not symmetric, and a saving on one side can be paid on the other
OTHER_GROUPS = {"left hip four": LEFT_HIP_FOUR, "hip eight": HIP_EIGHT}
CONDITION_KEYS = ("exo", "tau", "scale", "cut")


@dataclass(frozen=True)
class Condition:
    """One row of the effect table (``parse_condition`` reads its text form)."""

    label: str
    human: Path
    """checkpoint whose pi_h walks (Stage 1-4)"""
    exo: Optional[str] = None
    """pi_e: None = the human checkpoint's own (none for a Stage 1-2 checkpoint), a checkpoint path, or "none"
    (u = 0: the device worn and unpowered)"""
    tau_max_nm: Optional[float] = None
    """the torque limit (N m); None: the human checkpoint's stage's (Stage 4: 25, Stage 2: 0)"""
    torque_scale: Optional[float] = None
    """fraction of u x tau_max applied, in [0, 1]; None: the human checkpoint's (1, or 0 for a control run)"""
    cut_s: Optional[float] = None
    """the device switched off (torque scale 0) from this time of every episode (s); None: never"""

    def text(self) -> str:
        parts = [f"{self.label}={self.human}"]
        for key, value in zip(CONDITION_KEYS, (self.exo, self.tau_max_nm, self.torque_scale, self.cut_s)):
            if value is not None:
                parts.append(f"{key}={value:g}" if isinstance(value, float) else f"{key}={value}")
        return ",".join(parts)


def parse_condition(text: str) -> Condition:
    """``LABEL=HUMAN[,exo=PATH|none][,tau=NM][,scale=X][,cut=S]`` -> Condition; a bad entry is an EvaluationError
    naming it."""
    label, sep, rest = text.partition("=")
    if not sep or not label.strip() or not rest.strip():
        raise EvaluationError(f"--condition {text!r}: expected LABEL=HUMAN_CHECKPOINT[,exo=PATH|none][,tau=NM]"
                              f"[,scale=X][,cut=S]")
    human, *options = rest.split(",")
    values: dict[str, Any] = {}
    for opt in options:
        key, sep, value = opt.partition("=")
        key = key.strip()
        if not sep or key not in CONDITION_KEYS:
            raise EvaluationError(f"--condition {text!r}: unknown option {opt!r}; the options are "
                                  f"{', '.join(k + '=' for k in CONDITION_KEYS)}")
        if key == "exo":
            values["exo"] = value.strip()
            continue
        try:
            number = float(value)
        except ValueError:
            raise EvaluationError(f"--condition {text!r}: {key}={value!r} is not a number") from None
        if key == "tau" and not 0 <= number <= 25.0:
            raise EvaluationError(f"--condition {text!r}: tau={number:g} N m outside [0, 25] (the X8-25 peak)")
        if key == "scale" and not 0 <= number <= 1:
            raise EvaluationError(f"--condition {text!r}: scale={number:g} outside [0, 1]")
        if key == "cut" and not (math.isfinite(number) and number >= 0):
            raise EvaluationError(f"--condition {text!r}: cut={number:g} s must be >= 0")
        values[{"tau": "tau_max_nm", "scale": "torque_scale", "cut": "cut_s"}[key]] = number
    return Condition(label=label.strip(), human=Path(human.strip()), **values)


def steady_start_s(cut_s: Optional[float]) -> float:
    """Where an episode's steady state starts (s): after the reference start, and after a device cut."""
    return STEADY_START_S if cut_s is None else max(STEADY_START_S, cut_s + CUT_GUARD_S)


# --------------------------------------------------------------------------------------------------
# Rollouts
# --------------------------------------------------------------------------------------------------
class ConditionPolicy:
    """pi_h of one checkpoint with pi_e of the same, another, or none: the env action for an observation."""

    def __init__(self, cond: Condition, cache: dict[Path, CheckpointPolicy]) -> None:
        def load(path: Path) -> CheckpointPolicy:
            if path not in cache:
                cache[path] = CheckpointPolicy(path)
            return cache[path]

        self.human = load(cond.human)
        if self.human.stage < 2 and (cond.exo not in (None, "none") or cond.tau_max_nm):
            raise EvaluationError(f"condition {cond.label!r}: {cond.human} is a Stage 1 checkpoint, trained "
                                  f"without the exo; give a Stage 2-4 human")
        if cond.exo == "none":
            self.exo: Optional[CheckpointPolicy] = None
        elif cond.exo is None:
            self.exo = self.human if self.human.exo is not None else None
        else:
            self.exo = load(Path(cond.exo))
            if self.exo.exo is None:
                raise EvaluationError(f"condition {cond.label!r}: exo={cond.exo} has no exo policy (a Stage "
                                      f"{self.exo.stage} checkpoint)")
        self.stage = self.human.stage
        self.overrides = dict(self.human.env_overrides)
        # only a fall ends an episode early (the training-time slow-walking and pose-error rules are off)
        self.overrides.update(min_mean_speed_m_s=0.0, max_joint_error_rad=1e6)
        if cond.tau_max_nm is not None:
            self.overrides["tau_max_nm"] = cond.tau_max_nm
        if cond.torque_scale is not None:
            self.overrides["exo_torque_scale"] = cond.torque_scale

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        parts = [self.human.human_action(obs)]
        if self.stage >= 2:
            parts.append(self.exo.exo_action(obs) if self.exo is not None else np.zeros(2, np.float32))
        return np.concatenate(parts).astype(np.float64)


def run_episode(policy: ConditionPolicy, seconds: float, seed: int, cut_s: Optional[float],
                joints: Sequence[str] = ()) -> dict[str, Any]:
    """One deterministic episode of ``seconds`` from the reference start of ``seed`` (ends early at a fall).
    Besides ``simulate``'s record: ``muscle_state`` (the muscles' states per step, read after each step,
    ``metabolics.MuscleStateRecorder``; with ``joints``, the actuators' power at those joints as well),
    ``muscle_parameters`` and ``body_mass_kg`` (the human's, without the exo)."""
    import smat_env

    cut_step = None if cut_s is None else int(round(cut_s / CONTROL_DT_S))
    held: dict[str, Any] = {}

    def on_step(step: int, env: Any, info: dict) -> None:
        if cut_step is not None and step + 1 == cut_step:  # from the next step on: no torque
            env.set_exo_torque_scale(0.0)
        if "recorder" not in held:  # read only: the rollout is the same with or without it
            dofs = [env.kin.dadr(j) for j in joints] if joints else None
            held["recorder"] = metabolics.MuscleStateRecorder(smat_env.N_MUSCLES, dofs)
            held["body_mass_kg"] = env.body_weight_n / smat_env.GRAVITY_M_S2
        held["recorder"].record(env.model, env.data)

    run = simulate(policy, policy.stage, seconds, seed, policy.overrides, on_step=on_step, max_episodes=1)
    run["fell"] = bool(run["episode_ended"][0])
    if "recorder" in held:
        run["muscle_state"] = held["recorder"].arrays()
        run["muscle_parameters"] = held["recorder"].params
        run["body_mass_kg"] = held["body_mass_kg"]
    return run


def episode_measures(run: dict[str, Any], cut_s: Optional[float] = None) -> dict[str, Any]:
    """One episode's steady-state numbers (module docstring); only the fall record where it has no steady
    right-leg cycle. With the device cut at ``cut_s``, steady state starts ``CUT_GUARD_S`` after the cut."""
    import smat_env

    n = len(run["speed"])
    end_ok = n - (int(round(FALL_GUARD_S / CONTROL_DT_S)) if run["fell"] else 0)
    start = int(round(steady_start_s(cut_s) / CONTROL_DT_S))
    keep = lambda cyc: [(a, b) for a, b, *_ in cyc if a >= start and b <= end_ok]  # noqa: E731
    cycles = {s: keep(heel_strike_cycles(run["foot_bw"][:, k], run["episode"])) for k, s in enumerate("rl")}
    out: dict[str, Any] = {"fell": run["fell"], "time_s": n * CONTROL_DT_S, "n_cycles_r": len(cycles["r"]),
                           "n_cycles_l": len(cycles["l"])}
    if not cycles["r"]:
        return out
    a, b = cycles["r"][0][0], cycles["r"][-1][1]  # the steady window: whole right strides
    out["steady_window"] = (a, b)
    act = run["act"][a:b]
    out["speed_m_s"] = float(np.mean(run["speed"][a:b]))
    out["activation"] = {name: float(act[:, i].mean()) for i, name in enumerate(smat_env.MUSCLES)}
    out["activation_all"] = float(act.mean())
    out["activation_hip_eight"] = float(np.mean([out["activation"][m] for m in HIP_EIGHT]))
    u, tau, dq = run["u"][a:b], run["tau"][a:b], run["dq_hip"][a:b]
    out["mean_abs_tau_nm"] = float(np.mean(np.abs(tau)))
    out["rms_delta_u"] = float(np.sqrt(np.mean(np.diff(run["u"][a - 1:b], axis=0) ** 2)))
    out["positive_power_fraction"] = positive_power_fraction(tau * dq)
    out["mean_abs_u"] = float(np.mean(np.abs(u)))
    out["saturated_frac"] = float(np.mean(np.abs(u) >= 0.95))
    # the cycle-mean command of this episode, both legs' cycles: from heel strike, and from peak hip flexion
    curves = [normalize_cycles(run["u"][:, k], cycles[s]) for k, s in enumerate("rl") if cycles[s]]
    out["u_profile_hs"] = np.concatenate(curves).mean(0)
    hip = [(k, [(a + i, a + j) for i, j in segment_cycles(run["q"][a:b, 3 * k], 1.0 / CONTROL_DT_S)])
           for k in range(2)]
    flex = [normalize_cycles(run["u"][:, k], cyc) for k, cyc in hip if cyc]
    out["u_profile_pf"] = np.concatenate(flex).mean(0) if flex else None
    if "muscle_state" in run:  # metabolic cost over the same window, from the states already read
        window = {k: v[a:b] for k, v in run["muscle_state"].items()}
        out["metabolics"] = metabolics.window_metabolics(window, run["muscle_parameters"], run["body_mass_kg"],
                                                         out["speed_m_s"])
    return out


# --------------------------------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------------------------------
def bootstrap_indices(n: int, rng: np.random.Generator, resamples: int = BOOTSTRAP_RESAMPLES) -> np.ndarray:
    """(resamples, n) episode indices drawn with replacement."""
    return rng.integers(0, n, size=(resamples, n))


def interval(samples: np.ndarray) -> tuple[float, float]:
    """The central ``CONFIDENCE`` percentile interval of bootstrap replicates (NaN replicates ignored)."""
    lo, hi = np.nanpercentile(samples, [50 * (1 - CONFIDENCE), 50 * (1 + CONFIDENCE)])
    return float(lo), float(hi)


def mean_ci(values: Sequence[float], rng: np.random.Generator) -> dict[str, Any]:
    """{mean, ci: [lo, hi], n} of per-episode ``values`` (None entries left out); mean None when there are none."""
    x = np.asarray([v for v in values if v is not None], dtype=np.float64)
    if not x.size:
        return {"mean": None, "ci": None, "n": 0}
    reps = x[bootstrap_indices(x.size, rng)].mean(1)
    return {"mean": float(x.mean()), "ci": list(interval(reps)), "n": int(x.size)}


def pct_change_ci(cond: np.ndarray, base: np.ndarray, rng: np.random.Generator) -> dict[str, Any]:
    """% change of the mean over muscles of per-muscle % changes: ``cond`` and ``base`` are (episodes, muscles)
    per-episode mean activations; both conditions' episodes are resampled independently."""
    def stat(c: np.ndarray, b: np.ndarray) -> np.ndarray:
        return 100.0 * (c / b - 1.0).mean(-1)

    if not len(cond) or not len(base):
        return {"mean": None, "ci": None, "n": [len(cond), len(base)]}
    point = float(stat(cond.mean(0), base.mean(0)))
    c = cond[bootstrap_indices(len(cond), rng)].mean(1)
    b = base[bootstrap_indices(len(base), rng)].mean(1)
    return {"mean": point, "ci": list(interval(stat(c, b))), "n": [len(cond), len(base)]}


def profile_stats(profiles: list[np.ndarray], rng: np.random.Generator) -> Optional[dict[str, Any]]:
    """Cycle-mean command over episodes (each episode's cycle mean weighted equally), its pointwise 95 % band,
    and the flexion / extension peaks with intervals (``assistance_peaks`` of every bootstrap replicate)."""
    if not profiles:
        return None
    p = np.asarray(profiles)
    pct = np.linspace(0, 100, N_CYCLE_POINTS)
    reps = p[bootstrap_indices(len(p), rng)].mean(1)
    peaks = [assistance_peaks(pct, r) for r in reps]
    point = assistance_peaks(pct, p.mean(0))
    lo, hi = np.percentile(reps, [50 * (1 - CONFIDENCE), 50 * (1 + CONFIDENCE)], axis=0)
    out: dict[str, Any] = {"pct": pct, "mean": p.mean(0), "band": [lo, hi], "n_episodes": len(p)}
    for key, value in point.items():
        out[key] = {"mean": value, "ci": list(interval(np.array([q[key] for q in peaks])))}
    return out


# --------------------------------------------------------------------------------------------------
# The conditions side by side
# --------------------------------------------------------------------------------------------------
def measure_effect(conditions: Sequence[Condition], *, episodes: int, seconds: float, seed: int,
                   baseline: str, controls: Sequence[str] = (), progress: bool = True,
                   start_offset_rad: float = 0.0) -> dict[str, Any]:
    """Every condition over the same ``episodes`` seeds; per-condition figures with intervals, and the right
    hip four's % change of each condition against ``baseline`` and of the first condition against each of
    ``controls`` (labels). ``start_offset_rad``: added to every start's hip, knee and ankle angles (the
    perturbation of a spread run; ``StageConfig.start_offset_rad``). Returns a JSON-ready dict (profiles as
    arrays)."""
    labels = [c.label for c in conditions]
    if len(set(labels)) != len(labels):
        raise EvaluationError(f"condition labels must differ, got {labels}")
    for name in [baseline, *controls]:
        if name not in labels:
            raise EvaluationError(f"no condition labelled {name!r}; the conditions are {', '.join(labels)}")
    for cond in conditions:
        start = steady_start_s(cond.cut_s)
        if seconds <= start + 1.5:
            raise EvaluationError(f"--seconds {seconds:g}: condition {cond.label!r} needs more than {start + 1.5:g} "
                                  f"s per episode to hold steady gait cycles after its first {start:g} s")
    seeds = list(range(seed, seed + episodes))
    cache: dict[Path, CheckpointPolicy] = {}
    per: dict[str, list[dict[str, Any]]] = {}
    applied: dict[str, tuple[float, float, bool]] = {}  # per condition: tau_max (N m), torque scale, has pi_e
    for i, cond in enumerate(conditions):
        policy = ConditionPolicy(cond, cache)
        if start_offset_rad:
            policy.overrides["start_offset_rad"] = float(start_offset_rad)
        rows = []
        for k, s in enumerate(seeds):
            run = run_episode(policy, seconds, s, cond.cut_s)
            rows.append(episode_measures(run, cond.cut_s))
            if progress and ((k + 1) % 10 == 0 or k + 1 == len(seeds)):
                print(f"effect: [{i + 1}/{len(conditions)}] {cond.label}: {k + 1}/{len(seeds)} episodes, "
                      f"{sum(r['fell'] for r in rows)} fell", flush=True)
        per[cond.label] = rows
        applied[cond.label] = (float(run["tau_max_nm"]), float(policy.overrides.get("exo_torque_scale", 1.0)),
                               policy.exo is not None)

    rng = np.random.default_rng(BOOTSTRAP_SEED)
    result: dict[str, Any] = {
        "episodes": episodes, "seconds": seconds, "seeds": seeds, "baseline": baseline, "controls": list(controls),
        "steady_start_s": STEADY_START_S, "fall_guard_s": FALL_GUARD_S, "speed_band_m_s": SPEED_BAND_M_S,
        "bootstrap": {"resamples": BOOTSTRAP_RESAMPLES, "seed": BOOTSTRAP_SEED, "confidence": CONFIDENCE},
        "conditions": {},
    }
    for cond in conditions:
        rows = per[cond.label]
        steady = [r for r in rows if "activation" in r]
        walks = [not r["fell"] for r in rows]
        in_band = [w and "speed_m_s" in r and SPEED_BAND_M_S[0] <= r["speed_m_s"] <= SPEED_BAND_M_S[1]
                   for w, r in zip(walks, rows)]
        tau_max, scale, has_exo = applied[cond.label]
        commanded = has_exo  # the exo columns describe a policy that commands the device
        c: dict[str, Any] = {
            "spec": cond.text(), "human": str(cond.human), "exo": cond.exo, "tau_max_nm": tau_max,
            "torque_scale": scale, "cut_s": cond.cut_s, "exo_commands": commanded,
            "steady_start_s": steady_start_s(cond.cut_s),
            "walks": int(sum(walks)), "falls": int(sum(r["fell"] for r in rows)), "in_speed_band": int(sum(in_band)),
            "n_steady_episodes": len(steady), "n_cycles_r": int(sum(r["n_cycles_r"] for r in rows)),
            "n_cycles_l": int(sum(r["n_cycles_l"] for r in rows)),
            "time_to_fall_s": mean_ci([r["time_s"] for r in rows], rng),
        }
        for key in ("speed_m_s", "activation_all", "activation_hip_eight"):
            c[key] = mean_ci([r.get(key) for r in steady], rng)
        c["activation_hip"] = {m: mean_ci([r["activation"][m] for r in steady], rng) for m in HIP_EIGHT}
        for key in ("mean_abs_tau_nm", "rms_delta_u", "positive_power_fraction", "mean_abs_u", "saturated_frac"):
            c[key] = mean_ci([r.get(key) for r in steady], rng) if commanded else None
        c["u_profile_heel_strike"] = profile_stats([r["u_profile_hs"] for r in steady], rng) if commanded else None
        c["u_profile_peak_flexion"] = profile_stats([r["u_profile_pf"] for r in steady
                                                     if r.get("u_profile_pf") is not None], rng) if commanded else None
        result["conditions"][cond.label] = c

    def four(label: str) -> np.ndarray:
        return group_activations(per[label], RIGHT_HIP_FOUR)

    for cond in conditions:
        c = result["conditions"][cond.label]
        c["right_four_change_pct_vs_baseline"] = (None if cond.label == baseline
                                                  else pct_change_ci(four(cond.label), four(baseline), rng))
    first = conditions[0].label
    result["device_effect"] = {ctrl: pct_change_ci(four(first), four(ctrl), rng) for ctrl in controls}
    result["device_effect_of"] = first
    add_metabolics(result, per, baseline, controls)
    # after every figure above, so that adding it left their bootstrap draws (and numbers) as they were
    result["device_effect_other_groups"] = other_group_effects(per, first, controls, rng)
    return result


def group_activations(rows: Sequence[dict[str, Any]], muscles: Sequence[str]) -> np.ndarray:
    """(episodes, muscles) mean activations of the steady episodes in ``rows`` (those with an "activation")."""
    return np.asarray([[r["activation"][m] for m in muscles] for r in rows if "activation" in r])


def other_group_effects(per: dict[str, list[dict[str, Any]]], first: str, controls: Sequence[str],
                        rng: np.random.Generator) -> dict[str, dict[str, Any]]:
    """The device effect of condition ``first`` against each control on ``OTHER_GROUPS`` (``pct_change_ci``)."""
    return {ctrl: {g: pct_change_ci(group_activations(per[first], ms), group_activations(per[ctrl], ms), rng)
                   for g, ms in OTHER_GROUPS.items()} for ctrl in controls}


# --------------------------------------------------------------------------------------------------
# Metabolic cost (smat.metabolics) of the same steady windows
# --------------------------------------------------------------------------------------------------
METABOLIC_GROUPS = {
    "right hip four": RIGHT_HIP_FOUR, "left hip four": LEFT_HIP_FOUR,
    "right leg": tuple(m for m in metabolics.MUSCLES if m.endswith("_r")),
    "left leg": tuple(m for m in metabolics.MUSCLES if m.endswith("_l")),
}


def difference_ci(cond: Sequence[float], base: Sequence[float], rng: np.random.Generator) -> dict[str, Any]:
    """{mean, ci, n} of mean(cond) - mean(base) over per-episode values, both conditions' episodes resampled
    independently (as ``pct_change_ci``)."""
    c, b = np.asarray(cond, dtype=np.float64), np.asarray(base, dtype=np.float64)
    if not c.size or not b.size:
        return {"mean": None, "ci": None, "n": [int(c.size), int(b.size)]}
    reps = c[bootstrap_indices(c.size, rng)].mean(1) - b[bootstrap_indices(b.size, rng)].mean(1)
    return {"mean": float(c.mean() - b.mean()), "ci": list(interval(reps)), "n": [int(c.size), int(b.size)]}


def _metabolic_rows(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    return [r["metabolics"] for r in rows if "metabolics" in r]


def _group_rate(m: dict[str, Any], names: Sequence[str]) -> float:
    return float(sum(m["muscle_rate_w_kg"][x] for x in names))


def metabolic_stats(rows: Sequence[dict[str, Any]], rng: np.random.Generator) -> Optional[dict[str, Any]]:
    """Per model: net and gross rate (W/kg), cost of transport (J/kg/m), each component, muscle and muscle group
    (W/kg of body), each a ``mean_ci`` over the steady episodes; and the fibres' positive / negative power.
    None without a steady episode."""
    mets = _metabolic_rows(rows)
    if not mets:
        return None
    out: dict[str, Any] = {"n_episodes": len(mets)}
    for model in metabolics.MODELS:
        ms = [m[model] for m in mets]
        out[model] = {
            **{key: mean_ci([m[key] for m in ms], rng) for key in ("net_rate_w_kg", "gross_rate_w_kg", "cot_j_kg_m")},
            "components_w_kg": {k: mean_ci([m["components_w_kg"][k] for m in ms], rng)
                                for k in ms[0]["components_w_kg"]},
            "group_rate_w_kg": {g: mean_ci([_group_rate(m, names) for m in ms], rng)
                                for g, names in METABOLIC_GROUPS.items()},
            "muscle_rate_w_kg": {x: mean_ci([m["muscle_rate_w_kg"][x] for m in ms], rng) for x in metabolics.MUSCLES},
        }
    for key in ("positive_fibre_power_w_kg", "negative_fibre_power_w_kg"):
        out[key] = mean_ci([m[key] for m in mets], rng)
    return out


def metabolic_change(cond_rows: Sequence[dict[str, Any]], base_rows: Sequence[dict[str, Any]],
                     rng: np.random.Generator, muscles: bool = False) -> dict[str, Any]:
    """Per model: % change of the net rate and of the cost of transport (``pct_change_ci`` of the whole-body
    figure), and per muscle group the change in W/kg of body and in %; with ``muscles``, per muscle too."""
    c_met, b_met = _metabolic_rows(cond_rows), _metabolic_rows(base_rows)
    out: dict[str, Any] = {}
    for model in metabolics.MODELS:
        c, b = [m[model] for m in c_met], [m[model] for m in b_met]

        def col(ms: list, key: str) -> np.ndarray:
            return np.asarray([[m[key]] for m in ms if m[key] is not None], dtype=np.float64).reshape(-1, 1)

        def parts(names: dict[str, Sequence[str]]) -> dict[str, Any]:
            res = {}
            for label, group in names.items():
                cv, bv = [_group_rate(m, group) for m in c], [_group_rate(m, group) for m in b]
                res[label] = {"delta_w_kg": difference_ci(cv, bv, rng),
                              "change_pct": pct_change_ci(np.reshape(cv, (-1, 1)), np.reshape(bv, (-1, 1)), rng)}
            return res

        out[model] = {"net_rate_pct": pct_change_ci(col(c, "net_rate_w_kg"), col(b, "net_rate_w_kg"), rng),
                      "cot_pct": pct_change_ci(col(c, "cot_j_kg_m"), col(b, "cot_j_kg_m"), rng),
                      "groups": parts(METABOLIC_GROUPS)}
        if muscles:
            out[model]["muscles"] = parts({x: (x,) for x in metabolics.MUSCLES})
    return out


def add_metabolics(result: dict[str, Any], per: dict[str, list[dict[str, Any]]], baseline: str,
                   controls: Sequence[str]) -> None:
    """Into ``result``: per condition its metabolic figures and change against ``baseline``; the first condition's
    change against the baseline and each control, per muscle (``metabolic_effect``). Its own bootstrap stream
    (seeded as the others), so that adding it leaves every other figure as it was."""
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    result["metabolic_models"] = {k: metabolics.MODEL_LABELS[k] for k in metabolics.MODELS}
    result["basal_rate_w_kg"] = metabolics.BASAL_RATE_W_KG
    for label, c in result["conditions"].items():
        c["metabolics"] = metabolic_stats(per[label], rng)
        c["metabolic_change_vs_baseline"] = None if label == baseline else metabolic_change(per[label], per[baseline],
                                                                                             rng)
    first = next(iter(result["conditions"]))
    against = [x for x in dict.fromkeys([baseline, *controls]) if x != first]
    result["metabolic_effect"] = {x: metabolic_change(per[first], per[x], rng, muscles=True) for x in against}


# --------------------------------------------------------------------------------------------------
# Report: one Markdown table, one Fig. 3-style profile figure
# --------------------------------------------------------------------------------------------------
# The paper's numbers (Sec. III-B, Fig. 3-4): right hip four -10.1 % Stage 2 -> 4, flexion peak 0.83 at 75 % of the
# cycle from heel strike, 10 % negative work.
PAPER_EFFECT = dict(right_four_change_pct=-10.1, flexion_peak=0.83, flexion_peak_pct=75.0,
                    positive_power_fraction=0.90)


def fmt_ci(stat: Optional[dict[str, Any]], nd: int = 2, unit: str = "") -> str:
    """``mean [lo, hi]`` of a ``mean_ci``-style dict, or an em dash."""
    if not stat or stat.get("mean") is None:
        return "—"
    ci = stat.get("ci")
    text = f"{stat['mean']:.{nd}f}{unit}"
    return text + (f" [{ci[0]:.{nd}f}, {ci[1]:.{nd}f}]" if ci else "")


def effect_markdown(result: dict[str, Any], command: str = "") -> str:
    from smat.report import markdown_table

    conds = result["conditions"]
    base = result["baseline"]
    head = (f"# The device effect (`evaluate.py effect`)\n\n{result['episodes']} deterministic episodes of "
            f"{result['seconds']:g} s per condition (seeds {result['seeds'][0]}–{result['seeds'][-1]}, the same "
            f"starts for every condition), env terminations off but the fall (pelvis < 0.70 m). Steady state: "
            f"gait cycles from {result['steady_start_s']:g} s on, none within {result['fall_guard_s']:g} s of a "
            f"fall. Every figure: mean over episodes [95 % bootstrap interval, {result['bootstrap']['resamples']} "
            f"resamples of episodes]. “walks”: no fall in the episode; “in band”: walks at "
            f"{result['speed_band_m_s'][0]:.2f}–{result['speed_band_m_s'][1]:.2f} m/s.\n\n")
    if command:
        head += f"Command:\n\n    {command}\n\n"
    rows = []
    for label, c in conds.items():
        hs = c["u_profile_heel_strike"] or {}
        pf = c["u_profile_peak_flexion"] or {}
        rows.append([
            label, f"{c['walks']}/{result['episodes']} / {c['falls']}", c["in_speed_band"],
            f"{c['n_steady_episodes']} / {c['n_cycles_r']}", fmt_ci(c["speed_m_s"], 2),
            fmt_ci(c["right_four_change_pct_vs_baseline"], 1) if label != base else "baseline",
            fmt_ci(c["activation_hip_eight"], 3),
            fmt_ci(hs.get("flexion_peak"), 2), fmt_ci(hs.get("flexion_peak_pct"), 0),
            fmt_ci(hs.get("extension_peak"), 2), fmt_ci(hs.get("extension_peak_pct"), 0),
            fmt_ci(pf.get("flexion_peak_pct"), 0),
            fmt_ci(c["positive_power_fraction"], 2), fmt_ci(c["mean_abs_tau_nm"], 2), fmt_ci(c["rms_delta_u"], 3),
        ])
    p = PAPER_EFFECT
    rows.append(["paper (SMAT, Stage 4)", "", "", "", "1.25 (v*)", f"{p['right_four_change_pct']:.1f}", "",
                 f"{p['flexion_peak']:.2f}", f"{p['flexion_peak_pct']:.0f}", "", "", "", "0.90", "", ""])
    table = markdown_table(
        ["condition", "walks / falls", "in band", "steady episodes / right cycles", "speed (m/s)",
         f"right hip four vs {base} (%)", "hip eight mean a", "flexion peak û", "at (% from heel strike)",
         "extension peak û", "at (%)", "flexion peak at (% from peak hip flexion)", "positive-power fraction",
         "mean |τ| (N·m)", "RMS Δû per step"], rows)
    lines = [head, table]
    if result["device_effect"]:
        lines.append(f"\n## The device effect: {result['device_effect_of']} against its controls\n\n")
        other = result.get("device_effect_other_groups") or {}  # older metrics files lack it
        groups = list(OTHER_GROUPS) if other else []
        lines.append(markdown_table(["against", "right hip four (%)"] + [f"{g} (%)" for g in groups]
                                    + ["episodes (condition / control)"], [
            [ctrl, fmt_ci(eff, 1)] + [fmt_ci(other[ctrl][g], 1) for g in groups] + [f"{eff['n'][0]} / {eff['n'][1]}"]
            for ctrl, eff in result["device_effect"].items()]))
        if groups:
            lines.append("\nThe left hip four and the hip eight: the same statistic as the paper's right hip four, "
                         "over those muscles; the human is not symmetric, and a saving on one side can be paid on "
                         "the other.\n")
    muscles = [m for m in HIP_EIGHT]
    lines.append("\n## Mean activation of each hip muscle (steady state)\n\n")
    lines.append(markdown_table(["muscle"] + list(conds), [
        [m] + [fmt_ci(c["activation_hip"][m], 3) for c in conds.values()] for m in muscles]))
    lines.append("\nRight hip four: the mean over iliopsoas, gluteus maximus, rectus femoris and hamstrings (right) "
                 "of each muscle's % change of mean activation (the paper's −10.1 %). Peaks: the signed largest "
                 "(flexion) and smallest (extension) value of the cycle-mean û, both legs' cycles "
                 "(smat.rollouts.assistance_peaks). Positive-power fraction: positive exo work / total |work|.\n")
    lines.append(metabolic_markdown(result))
    return "".join(lines)


def metabolic_markdown(result: dict[str, Any]) -> str:
    """The metabolic sections of the effect table ("" for a result without them)."""
    from smat.report import markdown_table

    if "metabolic_effect" not in result:
        return ""
    conds, base, models = result["conditions"], result["baseline"], list(result["metabolic_models"])
    label = result["metabolic_models"]
    first = result["device_effect_of"] if result.get("device_effect") else next(iter(conds))
    out = [f"\n## Metabolic cost (steady state, smat.metabolics)\n\nNet metabolic rate: the muscles' summed rate "
           f"per kg "
           f"of the human (gross minus the basal {result['basal_rate_w_kg']:g} W/kg); cost of transport: net rate / "
           f"speed, per episode. {' and '.join(label.values())} (module docstring: the equations and choices).\n\n"]
    rows = []
    for name, c in conds.items():
        met, ch = c.get("metabolics"), c.get("metabolic_change_vs_baseline")
        row = [name]
        for model in models:
            m = (met or {}).get(model) or {}
            row += [fmt_ci(m.get("net_rate_w_kg"), 2), fmt_ci(m.get("cot_j_kg_m"), 2),
                    "baseline" if name == base else fmt_ci((ch or {}).get(model, {}).get("net_rate_pct"), 1)]
        row.append(fmt_ci((met or {}).get("positive_fibre_power_w_kg"), 2))
        rows.append(row)
    head = ["condition"]
    for model in models:
        head += [f"{label[model]}: net rate (W/kg)", "COT (J/kg/m)", f"vs {base} (%)"]
    out.append(markdown_table(head + ["positive fibre power (W/kg)"], rows))
    eff = result["metabolic_effect"]
    if eff:
        out.append(f"\n## The device effect in metabolic terms: {first} against {', '.join(eff)}\n\n")
        out.append(markdown_table(["against", "model", "net metabolic rate (%)", "cost of transport (%)",
                                   "episodes (condition / other)"], [
            [other, label[model], fmt_ci(e[model]["net_rate_pct"], 1), fmt_ci(e[model]["cot_pct"], 1),
             " / ".join(map(str, e[model]["net_rate_pct"]["n"]))] for other, e in eff.items() for model in models]))
        out.append(f"\n### Where it comes from: {first} minus each, W/kg of body [95 % interval] (% change)\n\n")
        for model in models if conds[first].get("metabolics") else ():
            rows = []
            for part in [*METABOLIC_GROUPS, *metabolics.MUSCLES]:
                kind = "groups" if part in METABOLIC_GROUPS else "muscles"
                rate = conds[first]["metabolics"][model]
                rate = (rate["group_rate_w_kg"] if kind == "groups" else rate["muscle_rate_w_kg"])[part]
                cells = [f"**{part}**" if kind == "groups" else part, fmt_ci(rate, 3)]
                for e in eff.values():
                    d = e[model][kind][part]
                    cells.append(f"{fmt_ci(d['delta_w_kg'], 3)} ({fmt_ci({'mean': d['change_pct']['mean']}, 0)} %)")
                rows.append(cells)
            out.append(f"{label[model]}:\n\n")
            out.append(markdown_table(["muscle", f"{first} (W/kg)"] + [f"minus {x}" for x in eff], rows) + "\n")
    return "".join(out)


def effect_figure(result: dict[str, Any]):
    """Fig. 3-style: each condition's cycle-mean û with its 95 % band, from heel strike and from peak hip flexion."""
    from smat.report import new_figure, style_cycle_axis

    fig, axes = new_figure(2, 1, size_in=(6.4, 6.4), title="Cycle-mean normalized exo command û (95 % band over "
                                                           "episodes)")
    colors = ("tab:red", "tab:blue", "tab:green", "tab:purple", "tab:orange", "tab:brown", "tab:pink", "tab:gray")
    for ax, key, origin in ((axes[0, 0], "u_profile_heel_strike", "heel strike"),
                            (axes[1, 0], "u_profile_peak_flexion", "peak hip flexion")):
        for i, (label, c) in enumerate(result["conditions"].items()):
            prof = c[key]
            if prof is None:
                continue
            color = colors[i % len(colors)]
            ax.plot(prof["pct"], prof["mean"], color=color, linewidth=1.6, label=f"{label} (n={prof['n_episodes']})")
            ax.fill_between(prof["pct"], prof["band"][0], prof["band"][1], color=color, alpha=0.2, linewidth=0)
        if key == "u_profile_heel_strike":
            ax.plot([PAPER_EFFECT["flexion_peak_pct"]], [PAPER_EFFECT["flexion_peak"]], "k*", markersize=9,
                    label="paper: flexion peak 0.83 at 75 %")
        style_cycle_axis(ax, "û (–)", xlabel=False)
        ax.set_xlabel(f"Gait cycle (%, 0 = {origin})")
        ax.set_ylim(-1.05, 1.05)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6, loc="lower left")
    return fig


# --------------------------------------------------------------------------------------------------
# Energetics of one checkpoint's gait (evaluate.py energetics): how human-like the simulated cost is
# --------------------------------------------------------------------------------------------------
ENERGETICS_JOINTS = tuple(f"{j}_{s}" for s in "rl" for j in ("hip_flexion", "hip_adduction", "hip_rotation",
                                                             "knee_angle", "ankle_angle", "mtp_angle"))


def _leaf_stats(items: Sequence[Any], rng: np.random.Generator) -> Any:
    """``mean_ci`` of every number leaf over a list of like-shaped nested dicts (None where a leaf is None)."""
    first = items[0]
    if isinstance(first, dict):
        return {k: _leaf_stats([it[k] for it in items], rng) for k in first}
    return mean_ci([x for x in items if x is not None], rng)


def measure_energetics(checkpoint: Path, *, episodes: int, seconds: float, seed: int,
                       progress: bool = True) -> dict[str, Any]:
    """``checkpoint``'s deterministic gait over ``episodes`` episodes (the effect's rollout and steady window):
    ``metabolics.episode_energetics`` of each, and each figure's mean with a 95 % bootstrap interval."""
    cond = Condition("energetics", Path(checkpoint))
    policy = ConditionPolicy(cond, {})
    per, falls = [], 0
    for k, s in enumerate(range(seed, seed + episodes)):
        run = run_episode(policy, seconds, s, None, joints=ENERGETICS_JOINTS)
        falls += run["fell"]
        m = episode_measures(run)
        if "steady_window" in m:
            a, b = m["steady_window"]
            window = {key: v[a:b] for key, v in run["muscle_state"].items()}
            stride_s = (b - a) * CONTROL_DT_S / m["n_cycles_r"]  # the window is whole right strides
            per.append(metabolics.episode_energetics(window, run["muscle_parameters"], run["body_mass_kg"],
                                                     m["speed_m_s"], ENERGETICS_JOINTS, stride_s))
            body_mass = run["body_mass_kg"]
        if progress:
            print(f"energetics: {k + 1}/{episodes} episodes, {falls} fell, {len(per)} steady", flush=True)
    if not per:
        raise EvaluationError(f"{checkpoint}: no episode holds a steady gait cycle (all {episodes} fell early)")
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    return {"checkpoint": str(checkpoint), "episodes": episodes, "seconds": seconds,
            "seeds": [seed, seed + episodes - 1],
            "falls": falls, "n_steady_episodes": len(per), "body_mass_kg": body_mass,
            "basal_rate_w_kg": metabolics.BASAL_RATE_W_KG, "steady_start_s": STEADY_START_S,
            "models": dict(metabolics.MODEL_LABELS), "figures": _leaf_stats(per, rng)}


def energetics_markdown(result: dict[str, Any], command: str = "") -> str:
    from smat.report import markdown_table

    f = result["figures"]
    head = (f"# Energetics of `{result['checkpoint']}` (`evaluate.py energetics`)\n\n{result['episodes']} "
            f"deterministic "
            f"episodes of {result['seconds']:g} s (seeds {result['seeds'][0]}–{result['seeds'][1]}), {result['falls']} "
            f"fell; {result['n_steady_episodes']} with steady right strides from {result['steady_start_s']:g} s. "
            f"Per kg of the human ({result['body_mass_kg']:.2f} kg, without the exo); mean over episodes [95 % "
            f"bootstrap interval].\n\n")
    if command:
        head += f"Command:\n\n    {command}\n\n"
    rows = [["speed (m/s)", fmt_ci(f["speed_m_s"], 2)], ["stride time (s)", fmt_ci(f["stride_s"], 3)],
            ["mean activation", fmt_ci(f["mean_activation"], 3)],
            ["muscle mass (kg; F_max / σ · ρ · L0, 26 muscles)", fmt_ci(f["muscle_mass_kg"], 1)]]
    for model, name in result["models"].items():
        m = f[model]
        rows += [[f"{name}: net metabolic rate (W/kg)", fmt_ci(m["net_rate_w_kg"], 2)],
                 [f"{name}: gross rate, + basal {result['basal_rate_w_kg']:g} W/kg (W/kg)",
                  fmt_ci(m["gross_rate_w_kg"], 2)],
                 [f"{name}: net cost of transport (J/kg/m)", fmt_ci(m["cot_j_kg_m"], 2)],
                 [f"{name}: muscle efficiency (positive fibre work / net metabolic energy)",
                  fmt_ci(m["efficiency"], 3)],
                 [f"{name}: share of the net rate that scales with muscle mass (Bhargava: activation and "
                  f"maintenance heat; Umberger: all heat)", fmt_ci(m["mass_proportional_share"], 2)],
                 [f"{name}: share of the net rate in the triceps surae (gastrocnemius, soleus)",
                  fmt_ci(m["triceps_surae_share"], 2)]]
        rows += [[f"{name}: {k.replace('_w', '')} (W/kg)", fmt_ci(v, 2)] for k, v in m["components_w_kg"].items()]
    rows += [["fibres' positive power, Σ max(−F_CE v, 0) (W/kg)", fmt_ci(f["positive_fibre_power_w_kg"], 2)],
             ["fibres' negative power (W/kg)", fmt_ci(f["negative_fibre_power_w_kg"], 2)],
             ["actuators' positive power, Σ max(−actuator_force · actuator_velocity, 0) (W/kg)",
              fmt_ci(f["positive_actuator_power_w_kg"], 2)],
             ["triceps surae's share of the fibres' positive power",
              fmt_ci(f["triceps_surae_positive_fibre_share"], 2)]]
    cc = f["co_contraction"]
    for side in "rl":
        rows.append([f"fibre work against each other, {'right' if side == 'r' else 'left'} leg (W/kg; share of its "
                     f"positive fibre power)", f"{fmt_ci(cc['per_leg_w_kg'][side], 2)} "
                     f"({fmt_ci(cc['per_leg_fraction_of_positive'][side], 2)})"])
    for joint, v in cc["per_joint_w_kg"].items():
        rows.append([f"fibre work against each other, muscles crossing {joint} (W/kg)", fmt_ci(v, 2)])
    cf = f["counterfactual"]
    rows.append([f"counterfactual: muscle mass scale to weigh {cf['mass_bound_kg']['mean']:.1f} kg (38.4 % of the "
                 f"body, Janssen et al. 2000's men's whole-body muscle)", fmt_ci(cf["mass_scale"], 2)])
    for model, name in result["models"].items():
        for key, what in (("mass_bound", "muscle mass at that bound"),
                          ("ideal_tendon_triceps", "triceps surae fibres isometric (an ideal elastic tendon)"),
                          ("no_work_against", "no fibre work against each other within a leg (work term only)"),
                          ("all_three", "all three of these at once")):
            if key in cf[model]:
                rows.append([f"{name}, net rate with {what} (W/kg)", fmt_ci(cf[model][key], 2)])
    table = markdown_table(["what", "measured"], rows)
    jp = f["joint_power_w_kg"]
    joints = markdown_table(["joint", "positive (W/kg)", "negative (W/kg)"],
                            [[j, fmt_ci(v["positive"], 3), fmt_ci(v["negative"], 3)] for j, v in jp.items()])
    sag = [j for j in jp if j.startswith(("hip_flexion", "knee_angle", "ankle_angle"))]
    total = sum(jp[j]["positive"]["mean"] for j in sag)
    return (head + table + "\n\n## Actuator power at each joint (qfrc_actuator · qvel, time mean)\n\n" + joints
            + f"\n\nSum of the positive power at hip flexion, knee and ankle, both legs: {total:.2f} W/kg.\n")
