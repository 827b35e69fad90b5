"""Does a deterministic policy walk? The one definition of the walking lines, and the recipe's pick rule.

``smat_env.walk_episodes`` rolls a policy out for a few deterministic episodes (reference-state starts, the env's
terminations off, a fall called when the pelvis drops below ``fall_height_m``) and counts what the walking goal
asks: episodes that walk the whole time with >= 7 heel strikes per leg, forward speed, mean activation, joint
RMSE. ``walking_lines`` here turns that into the goal's lines (``WALK_LINES``), each met or not. Used by
``bench/bench_train.py walks`` and, inside Stages 1-2 (``--walk-check-every``), by the recipe's rule: the
stage's output is the first checkpoint whose check on the starts reserved for picking (``PICK_STARTS_SEED``..)
meets every line. The benchmark's starts are seeds 0..29 and are never used to pick.

No simulator here (smat_env imports this module): the lines, the rule and the record only.
"""

from __future__ import annotations


# The starts reserved for picking a stage's output (seeds PICK_STARTS_SEED .. + episodes - 1): far from the
# evaluation's seeds 0..59 (evaluate.py effect, bench walks), so a pick never reads the benchmark's starts.
PICK_STARTS_SEED = 500

# The walking goal (issue #39's per-seed lines; README "a walking human"). min_strikes: heel strikes per leg in
# every episode that walks; an episode "walks" when it lasts the whole time with that many strikes per leg.
MIN_STRIKES_PER_LEG = 7
WALK_FRACTION = 0.9  # >= 9 of 10 episodes walk
SPEED_BAND_M_S = (1.10, 1.40)  # 1.25 +- 0.15 m/s
MAX_MEAN_ACTIVATION = 0.25
WALK_LINES = ("walks", "speed", "activation")  # the lines the pick rule asks; RMSE is reported, not asked


def walking_lines(r: dict[str, float]) -> dict[str, bool]:
    """The walking goal's lines for a ``walk_episodes`` result: ``walks`` (>= 90 % of the episodes walk the
    whole time with >= 7 heel strikes per leg), ``speed`` (mean forward speed in 1.25 +- 0.15 m/s) and
    ``activation`` (mean muscle activation <= 0.25), plus ``rmse`` (joint RMSE <= 0.15 rad; reported, not part
    of the pick rule, WALK_LINES)."""
    lo, hi = SPEED_BAND_M_S
    return {"walks": r["walked"] >= WALK_FRACTION * r["episodes"],
            "speed": lo <= r["speed_m_s"] <= hi,
            "activation": r["activation"] <= MAX_MEAN_ACTIVATION,
            "rmse": r["rmse_rad"] <= 0.15}


def meets_walking_lines(r: dict[str, float]) -> bool:
    """Every line the pick rule asks (WALK_LINES) is met."""
    lines = walking_lines(r)
    return all(lines[name] for name in WALK_LINES)


def walk_check_action(pick: dict, check: dict[str, float], *, has_effort_phase: bool,
                      stop_when_walks: bool, step: int = 0, effort_phase_by_step: int = 0) -> str | None:
    """What a stage run does after a walk check at ``step`` (the recipe's rule, in one place): ``"pick"`` (stop:
    this step is the stage's output) when ``stop_when_walks`` and every walking line is met; else
    ``"effort_phase"`` when the run has an effort phase that has not begun and >= 90 % of the episodes walked, or
    ``effort_phase_by_step`` (> 0) is reached, walking or not; else None (train on)."""
    if stop_when_walks and meets_walking_lines(check):
        return "pick"
    if has_effort_phase and pick["effort_phase_from_step"] is None and (
            walking_lines(check)["walks"] or 0 < effort_phase_by_step <= step):
        return "effort_phase"
    return None


def describe(r: dict[str, float]) -> str:
    """One line: the result and its lines."""
    lines = walking_lines(r)
    marks = ", ".join(f"{name} {'met' if lines[name] else 'not met'}" for name in WALK_LINES)
    return (f"walk {r['walked']}/{r['episodes']} | time to a fall {r['survived_s']:.2f} s | {r['speed_m_s']:.2f} m/s"
            f" | heel strikes r {r['strikes_r']:.1f}, l {r['strikes_l']:.1f} (fewest {r['min_strikes']:.0f}) | "
            f"activation {r['activation']:.3f} | RMSE {r['rmse_rad']:.3f} rad | {marks}")


# --------------------------------------------------------------------------------------------------
# The recipe's pick record (stage1_gait.py / stage2_mass.py --walk-check-every, --stop-when-walks)
# --------------------------------------------------------------------------------------------------
PICK_RULE = ("the first walk check (every --walk-check-every PPO iterations, on the starts reserved for picking) "
             "that meets every walking line: >= 90 % of the episodes walk 10 s with >= 7 heel strikes per leg, "
             "mean speed 1.25 +- 0.15 m/s, mean activation <= 0.25")


def new_pick_record(args) -> dict:
    """The empty record a stage run keeps in its checkpoint (key ``pick``) and run folder (walk_checks.json)."""
    return {"rule": PICK_RULE if getattr(args, "stop_when_walks", False) else None,
            "walk_check_every": int(getattr(args, "walk_check_every", 0)),
            "walk_check_seed": int(getattr(args, "walk_check_seed", PICK_STARTS_SEED)),
            "walk_check_episodes": int(getattr(args, "walk_check_episodes", 10)),
            "walk_checks": [], "effort_phase_from_step": None, "picked_at_step": None}


def write_walk_checks(run_folder: str, pick: dict) -> None:
    """``run_folder``/walk_checks.json: the pick record, written atomically."""
    import json
    import os

    from exo_device.contract import atomic_write

    os.makedirs(run_folder, exist_ok=True)
    text = json.dumps(pick, indent=1) + "\n"
    atomic_write(os.path.join(run_folder, "walk_checks.json"), lambda f: f.write(text.encode()))


def pick_summary(args, pick: dict) -> str:
    """The end-of-run words on the pick: picked at which step, or why not."""
    if not getattr(args, "stop_when_walks", False):
        return ""
    if pick["picked_at_step"] is not None:
        return f"; picked at {pick['picked_at_step']:,} steps by the walk check"
    return ("; NOT picked: no walk check met every walking line within --total-timesteps (the recipe's Stage "
            "ended without a walking human)")
