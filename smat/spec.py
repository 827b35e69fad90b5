"""The SMAT simulation's facts that need no simulator: muscles, observation layouts, reward terms, Table I.

``smat_env`` builds the environment from these and re-exports them; the modules that only read runs and
checkpoints take them from here, so that they import neither MuJoCo nor gymnasium: ``smat.nets`` (the
networks' input and output sizes), ``smat.train`` (episode statistics) and ``smat.learning_curves`` (each run's
reward weights). Plain Python; the only import is the exo observation's size from ``exo_device.contract``.
"""

from __future__ import annotations

from typing import Optional

from exo_device.contract import EXO_OBS_DIM

# myolegs26's muscles in its actuator order (SmatEnv checks the model against it), r first, then l.
MUSCLES = tuple(
    f"{name}_{side}"
    for side in ("r", "l")
    for name in (
        "abd", "add", "hamstrings", "bifemsh", "edl", "fdl", "glutmax",
        "iliopsoas", "rectfem", "vasti", "gastroc", "soleus", "tibant",
    )
)
N_MUSCLES = len(MUSCLES)  # 26

REWARD_TERMS = (
    "r_fwd", "r_muscle", "r_delta_a", "r_qpos", "r_qvel",
    "r_hip_act", "r_exo", "r_delta_tau", "r_constraint", "r_foot",
)
# Per-step gait metrics in ``info["metrics"]`` (not rewards): forward pelvis speed (m/s) and the RMS error of
# the imitated angles (pelvis tilt, hip, knee, ankle; rad). The vector env reports their per-episode means.
METRICS = ("forward_speed_m_s", "imitation_rmse_rad")

# --------------------------------------------------------------------------------------------------
# Observation layouts (SmatEnv's docstring says what each entry is)
# --------------------------------------------------------------------------------------------------
HUMAN_OBS_LAYOUT = (
    ("joint_q", 12), ("joint_dq", 12), ("root_height", 1), ("root_quat", 4), ("root_lin_vel", 3),
    ("root_ang_vel", 3), ("muscle_act", 26), ("muscle_length", 26), ("muscle_velocity", 26),
    ("muscle_force", 26), ("foot_force_bw", 4), ("phase_sin_cos", 2),
)
HUMAN_OBS_DIM = sum(n for _, n in HUMAN_OBS_LAYOUT)  # 145 (+2 exo torques in Stage 4)
HUMAN_OBS_EXO_TORQUE_LAYOUT = (("exo_torque", 2),)  # Stage 4 appends the current normalized torques [u_r, u_l]
CRITIC_EXTRA_LAYOUT = (("tau_max_frac", 1), ("exo_attached", 1), ("exo_abduction_q", 2), ("exo_abduction_dq", 2))
# The critic sees the human part (without the Stage 4 torques: its input is the same in every stage), the
# exo observation and the extras.
CRITIC_OBS_LAYOUT = (("human", HUMAN_OBS_DIM), ("exo", EXO_OBS_DIM)) + CRITIC_EXTRA_LAYOUT
CRITIC_OBS_DIM = sum(n for _, n in CRITIC_OBS_LAYOUT)  # 169 in every stage


# --------------------------------------------------------------------------------------------------
# Table I
# --------------------------------------------------------------------------------------------------
STAGES = (1, 2, 3, 4)


def table1_weights(stage: int) -> dict[str, float]:
    """Table I weights; every term not listed for a stage has weight 0 (inactive)."""
    if stage in (1, 2):
        w = dict(r_fwd=0.8, r_muscle=0.01, r_delta_a=0.005, r_qpos=1.0, r_qvel=1.0)
    elif stage == 3:
        w = dict(r_fwd=1.5, r_muscle=0.15, r_delta_a=0.05, r_hip_act=2.0, r_exo=4.0,
                 r_qpos=1.0, r_qvel=1.0, r_constraint=0.5, r_foot=0.3)
    else:
        w = dict(r_fwd=1.5, r_muscle=0.15, r_delta_a=0.05, r_hip_act=5.0, r_exo=4.0, r_delta_tau=1.0,
                 r_qpos=1.0, r_qvel=1.0, r_constraint=0.5, r_foot=0.3)
    return {k: float(w.get(k, 0.0)) for k in REWARD_TERMS}


def stage_weights(stage: int, overrides: Optional[dict[str, float]] = None) -> dict[str, float]:
    """The reward weights of a ``stage`` run: Table I with ``overrides`` merged in, as
    ``smat_env.stage_config(stage, weights=overrides).weights`` holds them (a test checks). An unknown stage
    or reward term is a ValueError."""
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}: the paper has stages 1, 2, 3 and 4")
    weights = table1_weights(stage)
    weights.update(overrides or {})
    unknown = set(weights) - set(REWARD_TERMS)
    if unknown:
        raise ValueError(f"unknown reward term(s) {sorted(unknown)}; the terms are {list(REWARD_TERMS)}")
    return weights
