"""SMAT simulation environment: a 26-muscle MuJoCo human with a bilateral hip exoskeleton.

This module is the simulation of the paper (Sec. II-A/B, Eq. 1-8, Table I), and the few things the four
stage scripts share beside it (they import only this module):

* ``build_model(exo_attached)`` loads myo-sim's ``myolegs26`` (26 muscles, 13 per side), fixes its scene
  (floor at z = 0, no invisible pedestal) and, for Stages 2-4, grafts ``assets/hip_exo.xml`` (5.94 kg) onto
  ``pelvis``/``femur_r``/``femur_l`` with one ideal torque motor per hip, coaxial with ``hip_flexion_r/l``.
* ``StageConfig`` / ``stage_config(stage)`` hold everything that changes between the paper's stages: exo
  attached or not, ``tau_max`` (0 / 6 / 25 N m), the Table I weights, hip-flexion imitation on or off, and
  whether the human observation is widened by the two exo torques (Stage 4). Every field is overridable.
* ``SmatEnv`` (``make_env(stage, **overrides)``) is a Gymnasium env with a dict observation
  ``{"human", "exo", "critic"}`` and one flat action (26 muscle excitations in [0, 1], then u_r, u_l in
  [-1, 1] where the exo is attached). Every reward term is a named function below; the step reward is their
  weighted sum, computed in one place (``SmatEnv._reward``), and ``info`` carries every unweighted term
  and its weight.
* ``SmatVecEnv`` (``make_vec_env(stage, num_envs, seed)``) steps many envs in worker processes (one per
  core) through shared memory, with same-step autoreset (see its docstring).
* ``ReferenceGait`` / ``load_reference(path)`` read the imitation reference (our ``assets/`` file built
  from Fukuchi et al. 2018, a MyoAssist-style ``.npz`` or an OpenSim-named CSV).
* ``ExoObsHistory`` (the exo actor's 18-number observation), ``ExoPolicy`` (the exported NumPy actor), the
  control period and the torque constants live in ``exo_device/contract.py`` (NumPy only, also imported by
  ``deploy_exo.py`` on the device) and are re-exported here, so simulation and hardware cannot disagree.
* The muscles, the observation layouts, ``REWARD_TERMS``, ``METRICS`` and Table I's weights live in
  ``smat/spec.py`` (plain data) and are re-exported here: what reads runs and checkpoints needs no simulator.
* For the stage scripts, re-exported from ``smat/train.py`` (the training plumbing, without a simulator):
  versioned, atomic checkpoints (``save_checkpoint`` / ``load_checkpoint``, errors as ``CheckpointError``),
  presets and ``usage_error``, the training device (``resolve_device``), Ctrl-C / SIGTERM handling
  (``StopRequest``), per-iteration episode statistics (``EpisodeLog``) and the run log (``RunLogger``:
  TensorBoard, progress.csv, learning_curve.png). The argument check against the simulation
  (``check_training_args``) is here.
* ``make_vec_env(..., backend="warp")`` hands over to ``smat/warp_backend.py``, the MuJoCo Warp version of the vector
  env (GPU), which uses this module's model builder, reward definitions and layouts.

Conventions: forward is world -y, up is +z; angles in rad, positive = hip flexion, knee extension
(knee flexion is negative), ankle dorsiflexion; exo commands u in [-1, 1], torque = u * tau_max, positive =
flexion.
"""

from __future__ import annotations

import atexit
import contextlib
import copy
import dataclasses
import functools
import hashlib
import io
import math
import multiprocessing as mp
import os
import signal
import traceback
import warnings
import weakref
from dataclasses import dataclass, field
from multiprocessing import shared_memory
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

from exo_device.contract import (  # noqa: F401  (re-exported: the stage scripts and tests import them from here)
    CONTROL_DT_S, EXO_OBS_DIM, EXO_OBS_LAYOUT, EXO_OBS_MIRROR, EXO_POLICY_FORMAT, TAU_MAX_PEAK_NM, ExoObsHistory,
    ExoPolicy, atomic_write,
)
from smat.spec import (  # noqa: F401  (re-exported, as above)
    CRITIC_EXTRA_LAYOUT, CRITIC_OBS_DIM, CRITIC_OBS_LAYOUT, HUMAN_OBS_DIM, HUMAN_OBS_EXO_TORQUE_LAYOUT,
    HUMAN_OBS_LAYOUT, METRICS, MUSCLES, N_MUSCLES, REWARD_TERMS, table1_weights,
)
from smat.train import (  # noqa: F401  (re-exported: the stage scripts call them as smat_env.<name>)
    BATCH_DEFAULTS, CHECKPOINT_KEYS, CHECKPOINT_OPTIONAL_KEYS, CHECKPOINT_VERSION, PRESETS, RESUME_MUST_MATCH,
    SATURATED_U, STAGE_SCRIPTS, CheckpointError, EpisodeLog, RunLogger, StopRequest, check_preset, check_resume_args,
    episode_statistics, exit_on_checkpoint_error, exo_saturation, exo_symmetric_of, human_excitation_of,
    keep_checkpoint, load_checkpoint, load_weights, loaded_from, merge_dict_flags, preset_args, preset_summary,
    print_doc_on_help, resolve_device, save_checkpoint, signal_name, usage_error,
)
from smat.walking import (  # noqa: F401  (under walk_episodes / walk_check below; PICK_STARTS_SEED, new_pick_record
    # and pick_summary re-exported for the recipe's stage scripts, stage1_gait.py and stage2_mass.py)
    MIN_STRIKES_PER_LEG, PICK_STARTS_SEED, new_pick_record, pick_summary, walk_check_action, write_walk_checks,
)
from smat.walking import describe as describe_walk  # noqa: E402

# Offscreen rendering needs a GL backend chosen before mujoco is imported; EGL works headless.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
import myo_sim  # noqa: E402
from gymnasium import spaces  # noqa: E402
from gymnasium.vector import AutoresetMode, VectorEnv  # noqa: E402
from gymnasium.vector.utils import batch_space  # noqa: E402

ASSETS_DIR = Path(__file__).resolve().parent / "assets"
EXO_XML = ASSETS_DIR / "hip_exo.xml"
DEFAULT_REFERENCE = ASSETS_DIR / "reference_gait.csv"

# --------------------------------------------------------------------------------------------------
# Constants of the paper and the model
# --------------------------------------------------------------------------------------------------
SIM_TIMESTEP_S = 0.002  # MuJoCo step of myolegs26
FRAME_SKIP = 10  # substeps per control step
assert SIM_TIMESTEP_S * FRAME_SKIP == CONTROL_DT_S  # 0.02 s: the paper's 50 Hz control (exo_device.contract)
TARGET_SPEED_M_S = 1.25  # v*
GRAVITY_M_S2 = 9.81
# The muscles (MUSCLES, N_MUSCLES), REWARD_TERMS, METRICS and Table I (table1_weights) are in smat.spec,
# imported above: the modules that read runs and checkpoints need them without a simulator.

HIP_MUSCLES = tuple(f"{n}_{s}" for s in ("r", "l") for n in ("iliopsoas", "glutmax", "rectfem", "hamstrings"))
EXO_ACTUATORS = ("exo_hip_flexion_r", "exo_hip_flexion_l")
EXO_ABDUCTION_JOINTS = ("exo_abduction_r", "exo_abduction_l")

# Joints whose angle and velocity the human actor observes (r first, then l).
BODY_JOINTS = tuple(
    f"{j}_{s}" for s in ("r", "l")
    for j in ("hip_flexion", "hip_adduction", "hip_rotation", "knee_angle", "ankle_angle", "mtp_angle")
)
FOOT_TOUCH_SENSORS = ("r_foot", "r_toes", "l_foot", "l_toes")
JOINT_LIMIT_SENSORS = tuple(f"{s}_{j}_sensor" for s in ("r", "l") for j in ("hip", "knee", "ankle", "mtp"))
FOOT_GEOMS = {"r": ("calcn_r_geom_1", "toes_r_geom_1"), "l": ("calcn_l_geom_1", "toes_l_geom_1")}

# Imitation coordinates (OpenSim names). pelvis_ty is the root height (m), pelvis_tilt the rotation of the
# pelvis about its own lateral (right) axis as OpenSim's pelvis_tilt (negative = anterior tilt).
IMITATION_COORDS = (
    "pelvis_ty", "pelvis_tilt",
    "hip_flexion_r", "hip_flexion_l", "knee_angle_r", "knee_angle_l", "ankle_angle_r", "ankle_angle_l",
)
REQUIRED_REFERENCE_COORDS = IMITATION_COORDS[2:]


# --------------------------------------------------------------------------------------------------
# The exo actor's observation (paper Sec. II-A) and the exported policy: in exo_device.contract (NumPy only, shared
# with deploy_exo.py on the device), re-exported here: EXO_OBS_LAYOUT, EXO_OBS_DIM, EXO_OBS_MIRROR, ExoObsHistory,
# ExoPolicy
# --------------------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------------------
# Reward terms (paper Eq. 2a-2e, 3-6 and Sec. II-B). Each returns the unweighted term.
# --------------------------------------------------------------------------------------------------
def r_fwd(v_m_s: float, v_target_m_s: float, dt: float) -> float:
    """Eq. 2a: dt * exp(-5 (v - v*)^2), v the forward pelvis speed (m/s)."""
    return dt * math.exp(-5.0 * (v_m_s - v_target_m_s) ** 2)


def r_muscle(act: np.ndarray, dt: float) -> float:
    """Eq. 2b: -dt * mean muscle activation."""
    return -dt * float(act.sum()) / act.size


def r_qpos(q: np.ndarray, q_ref: np.ndarray, w: np.ndarray, dt: float) -> float:
    """Eq. 2c: dt * sum_i w_i exp(-8 (q_i - q_i_ref)^2) over the imitation coordinates."""
    e = q - q_ref
    return dt * float(w @ np.exp(-8.0 * e * e))


def r_qvel(dq: np.ndarray, dq_ref: np.ndarray, rho: float, w: np.ndarray, dt: float, k: float = 8.0) -> float:
    """Eq. 2d: dt * sum_i w_i exp(-k (dq_i - rho dq_i_ref)^2), rho = v* / reference pelvis speed; the paper's
    kernel k = 8 (s^2/rad^2) is ~0 beyond 0.75 rad/s of error (StageConfig.qvel_kernel widens it)."""
    e = dq - rho * dq_ref
    return dt * float(w @ np.exp(-k * e * e))


def r_delta_a(act: np.ndarray, act_prev: np.ndarray, dt: float) -> float:
    """Eq. 2e: dt * mean_j exp(-4 (a_j,t - a_j,t-1)^2)."""
    e = act - act_prev
    return dt * float(np.exp(-4.0 * e * e).sum()) / e.size


def r_hip_act(act_hip: np.ndarray, dt: float) -> float:
    """Eq. 3: -dt * mean over the 8 hip muscles of a^2."""
    return -dt * float(act_hip @ act_hip) / act_hip.size


def r_exo_stage3(u: np.ndarray, omega: np.ndarray, dt: float, alpha_d: float) -> float:
    """Eq. 4: dt * sum_j alpha_d u_j^2 sign(u_j omega_j) (omega = hip flexion velocity, rad/s)."""
    return dt * float(alpha_d * (u * u * np.sign(u * omega)).sum())


def r_exo_stage4(
    u: np.ndarray, omega: np.ndarray, dt: float,
    alpha: float, beta: float, lambda_s: float, delta: float, omega_s: float,
) -> float:
    """Eq. 5: dt * sum_j (alpha u w_hat - beta u^2 - lambda_s max(0, |u| - delta)^2), w_hat = clip(omega/omega_s)."""
    w_hat = np.clip(omega / omega_s, -1.0, 1.0)
    excess = np.maximum(0.0, np.abs(u) - delta)
    return dt * float((alpha * u * w_hat - beta * u * u - lambda_s * excess * excess).sum())


def r_delta_tau(u: np.ndarray, u_prev: np.ndarray, dt: float) -> float:
    """Eq. 6: -dt * sum_j (u_j,t - u_j,t-1)^2."""
    e = u - u_prev
    return -dt * float((e * e).sum())


def r_constraint(joint_limit_forces: np.ndarray, body_weight_n: float, dt: float) -> float:
    """Sec. II-B: -dt * max_k |f_k| / (m g) over the joint-limit force sensors."""
    return -dt * float(np.abs(joint_limit_forces).max()) / body_weight_n


def r_foot(f_r_n: float, f_l_n: float, body_weight_n: float, dt: float, threshold: float) -> float:
    """Sec. II-B: -dt * max(0, (|f_r| + |f_l|) / (m g) - threshold), threshold 1.2 body weights."""
    return -dt * max(0.0, (abs(f_r_n) + abs(f_l_n)) / body_weight_n - threshold)


# Batched twins of the reward terms above, for the Warp vector env (smat/warp_backend.py): the same formulas over
# a leading batch axis of torch tensors (one row per world, float32 or float64), written with tensor
# methods only so that this module does not import torch. The scalar functions stay the definition;
# tests/test_warp_rewards.py checks each twin against them.
def r_fwd_batch(v_m_s, v_target_m_s: float, dt: float):
    """r_fwd per world: v (N,) -> (N,)."""
    return dt * (-5.0 * (v_m_s - v_target_m_s) ** 2).exp()


def r_muscle_batch(act, dt: float):
    """r_muscle per world: act (N, n) -> (N,)."""
    return -dt * act.mean(-1)


def r_qpos_batch(q, q_ref, w, dt: float):
    """r_qpos per world: q, q_ref (N, 8), w (8,) -> (N,)."""
    e = q - q_ref
    return dt * (w * (-8.0 * e * e).exp()).sum(-1)


def r_qvel_batch(dq, dq_ref, rho: float, w, dt: float, k: float = 8.0):
    """r_qvel per world: dq, dq_ref (N, 8), w (8,) -> (N,)."""
    e = dq - rho * dq_ref
    return dt * (w * (-k * e * e).exp()).sum(-1)


def r_delta_a_batch(act, act_prev, dt: float):
    """r_delta_a per world: act, act_prev (N, n) -> (N,)."""
    e = act - act_prev
    return dt * (-4.0 * e * e).exp().mean(-1)


def r_hip_act_batch(act_hip, dt: float):
    """r_hip_act per world: act_hip (N, 8) -> (N,)."""
    return -dt * (act_hip * act_hip).mean(-1)


def r_exo_stage3_batch(u, omega, dt: float, alpha_d: float):
    """r_exo (Eq. 4) per world: u, omega (N, 2) -> (N,)."""
    return dt * (alpha_d * u * u * (u * omega).sign()).sum(-1)


def r_exo_stage4_batch(u, omega, dt: float, alpha: float, beta: float, lambda_s: float, delta: float,
                       omega_s: float):
    """r_exo (Eq. 5) per world: u, omega (N, 2) -> (N,)."""
    w_hat = (omega / omega_s).clamp(-1.0, 1.0)
    excess = (u.abs() - delta).clamp(min=0.0)
    return dt * (alpha * u * w_hat - beta * u * u - lambda_s * excess * excess).sum(-1)


def r_delta_tau_batch(u, u_prev, dt: float):
    """r_delta_tau per world: u, u_prev (N, 2) -> (N,)."""
    e = u - u_prev
    return -dt * (e * e).sum(-1)


def r_constraint_batch(joint_limit_forces, body_weight_n: float, dt: float):
    """r_constraint per world: forces (N, k) -> (N,)."""
    return -dt * joint_limit_forces.abs().amax(-1) / body_weight_n


def r_foot_batch(f_r_n, f_l_n, body_weight_n: float, dt: float, threshold: float):
    """r_foot per world: f_r, f_l (N,) -> (N,)."""
    return -dt * ((f_r_n.abs() + f_l_n.abs()) / body_weight_n - threshold).clamp(min=0.0)


# --------------------------------------------------------------------------------------------------
# Stage configuration (Algorithm 1, Table I)
# --------------------------------------------------------------------------------------------------
# Per-coordinate imitation weights w_i (not given by the paper): MyoAssist's published tutorial values.
DEFAULT_QPOS_WEIGHTS = dict(pelvis_ty=0.1, pelvis_tilt=1.0, hip_flexion=0.2, knee_angle=1.0, ankle_angle=0.2)
DEFAULT_QVEL_WEIGHTS = dict(pelvis_ty=0.1, pelvis_tilt=0.1, hip_flexion=0.2, knee_angle=0.1, ankle_angle=0.1)


@dataclass(frozen=True)
class StageConfig:
    """Everything that differs between the paper's stages; every field can be overridden for ablations."""

    stage: int
    """Paper stage 1-4 (Algorithm 1)."""
    exo_attached: bool
    """Graft assets/hip_exo.xml (5.94 kg) onto the human (Stages 2-4)."""
    tau_max_nm: float
    """Exo torque limit tau_max (N m): torque = u * tau_max. 0 in Stage 2, 6 in Stage 3, 25 in Stage 4."""
    exo_reward: str
    """Which exo reward fills the r_exo slot: 'none', 'stage3' (Eq. 4) or 'stage4' (Eq. 5)."""
    hip_imitation: bool
    """Keep the hip-flexion imitation weights (Stages 1-2); zero them in Stages 3-4 (Table I footnote)."""
    human_obs_exo_torque: bool
    """Append the two current normalized exo torques [u_r, u_l] to the human observation (Stage 4)."""
    weights: dict[str, float] = field(default_factory=dict)
    """Table I weight of each reward term (keys REWARD_TERMS); 0 = inactive. Overrides merge into this."""
    qpos_joint_weights: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_QPOS_WEIGHTS))
    """w_i of r_qpos per coordinate (sides share one weight); MyoAssist tutorial values."""
    qvel_joint_weights: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_QVEL_WEIGHTS))
    """w_i of r_qvel per coordinate; MyoAssist tutorial values."""
    target_speed_m_s: float = TARGET_SPEED_M_S
    """v*, the forward pelvis speed rewarded by r_fwd (m/s)."""
    reference_path: Optional[str] = None
    """Reference gait file (.csv or .npz); None = assets/reference_gait.csv (Fukuchi et al. 2018)."""
    max_episode_steps: int = 1000
    """Truncation after this many control steps (1000 = 20 s)."""
    fall_height_m: float = 0.70
    """Terminate when the root (pelvis) height drops below this (standing height 0.915 m)."""
    max_joint_error_rad: float = 1.0
    """Terminate when any imitated angle (pelvis tilt, hip, knee, ankle) is this far from the reference."""
    start_offset_rad: float = 0.0
    """Added to the hip, knee and ankle angles of every reference-state start (rad): a perturbation far below
    any measurement (evaluate.py effect --perturb-rad 1e-9) that shows how far a chaotic rollout's lines move;
    0 = the reference pose, as in training."""
    alpha_d: float = 0.5
    """Eq. 4 weight alpha_d."""
    alpha: float = 0.3
    """Eq. 5 power weight alpha."""
    beta: float = 0.15
    """Eq. 5 torque-magnitude weight beta."""
    lambda_s: float = 2.0
    """Eq. 5 saturation penalty lambda_s."""
    delta: float = 0.8
    """Eq. 5 saturation threshold delta (normalized torque)."""
    omega_s_rad_s: float = 2.0
    """Eq. 5 velocity normalization omega_s (rad/s)."""
    foot_force_threshold_bw: float = 1.2
    """r_foot threshold in body weights."""
    min_mean_speed_m_s: float = 0.6
    """Terminate when the mean forward pelvis speed over the last ``speed_window_s`` is below this (m/s);
    0 = never. Not in the paper (it is silent on termination beyond falls): standing still earns ~55 % of
    the best per-step reward, and without this rule PPO buys survival by slowing down (README, fidelity)."""
    speed_window_s: float = 1.0
    """Window of the slow-walking termination (s); checked from the first full window after a reset."""
    qvel_kernel: float = 8.0
    """k of r_qvel's kernel exp(-k e^2), e the joint-rate error (rad/s): the paper's 8 is ~0 beyond 0.75 rad/s,
    flat where early policies' errors are (1.5-4 rad/s); 1 keeps a gradient out to ~2 rad/s."""
    exo_torque_scale: float = 1.0
    """Fraction of the commanded exo torque applied, in [0, 1]: torque = scale x u x tau_max. 1 = the device as
    commanded; 0 = the device worn and commanded (its policy runs, the rewards and observations see u) but no
    torque reaches the hips: the torque-zero and reward-neutral controls of the device effect (docs/effect.md).
    Not in the paper."""
    leg_self_collision: int = 1
    """1: the model's leg-against-leg contacts (25 mesh-mesh pairs femur/tibia/talus/calcaneus, right against
    left, and their dynamic twins); 0: none, the legs pass through each other (SmatEnv 1.10x the steps/s,
    bench/bench_env.py [4]; feet, pelvis and trunk still touch the floor). Not in the paper; myolegs26 ships them."""

    def __post_init__(self) -> None:
        if self.exo_reward not in ("none", "stage3", "stage4"):
            raise ValueError(f"exo_reward must be 'none', 'stage3' or 'stage4', got {self.exo_reward!r}")
        unknown = set(self.weights) - set(REWARD_TERMS)
        if unknown:
            raise ValueError(f"unknown reward term(s) {sorted(unknown)}; the terms are {list(REWARD_TERMS)}")
        if self.tau_max_nm < 0 or self.tau_max_nm > TAU_MAX_PEAK_NM:
            raise ValueError(f"tau_max_nm={self.tau_max_nm} outside [0, {TAU_MAX_PEAK_NM}] N m (X8-25 peak)")
        if not self.exo_attached and (self.tau_max_nm != 0 or self.human_obs_exo_torque):
            raise ValueError("tau_max_nm and human_obs_exo_torque need exo_attached=True")
        if not (math.isfinite(self.exo_torque_scale) and 0.0 <= self.exo_torque_scale <= 1.0):
            raise ValueError(f"exo_torque_scale must be in [0, 1], got {self.exo_torque_scale}")
        if self.exo_torque_scale != 1.0 and not self.exo_attached:
            raise ValueError("exo_torque_scale needs exo_attached=True")
        if not self.qvel_kernel > 0:
            raise ValueError(f"qvel_kernel must be positive, got {self.qvel_kernel}")
        if not self.max_joint_error_rad > 0:  # 0 or less would end every episode at its first step; NaN never
            raise ValueError(f"max_joint_error_rad must be positive (rad), got {self.max_joint_error_rad}")
        if self.leg_self_collision not in (0, 1):
            raise ValueError(f"leg_self_collision must be 0 or 1, got {self.leg_self_collision}")
        if self.min_mean_speed_m_s < 0 or self.speed_window_s < CONTROL_DT_S:
            raise ValueError(f"min_mean_speed_m_s must be >= 0 and speed_window_s >= {CONTROL_DT_S} s, got "
                             f"{self.min_mean_speed_m_s} and {self.speed_window_s}")


STAGE_DEFAULTS = {
    1: dict(exo_attached=False, tau_max_nm=0.0, exo_reward="none", hip_imitation=True, human_obs_exo_torque=False),
    2: dict(exo_attached=True, tau_max_nm=0.0, exo_reward="none", hip_imitation=True, human_obs_exo_torque=False),
    3: dict(exo_attached=True, tau_max_nm=6.0, exo_reward="stage3", hip_imitation=False, human_obs_exo_torque=False),
    4: dict(exo_attached=True, tau_max_nm=25.0, exo_reward="stage4", hip_imitation=False, human_obs_exo_torque=True),
}


def stage_config(stage: int, **overrides: Any) -> StageConfig:
    """The paper's configuration of ``stage`` (1-4) with ``overrides`` applied.

    ``weights`` overrides merge into Table I (``weights={"r_exo": 0.0}`` switches off only r_exo).
    """
    if stage not in STAGE_DEFAULTS:
        raise ValueError(f"unknown stage {stage!r}: the paper has stages 1, 2, 3 and 4")
    fields = {f.name for f in dataclasses.fields(StageConfig)} - {"stage"}
    unknown = set(overrides) - fields
    if unknown:
        raise TypeError(f"unknown StageConfig field(s) {sorted(unknown)}; valid: {sorted(fields)}")
    kwargs: dict[str, Any] = dict(STAGE_DEFAULTS[stage])
    weights = table1_weights(stage)
    weights.update(overrides.pop("weights", None) or {})
    kwargs.update(overrides)
    return StageConfig(stage=stage, weights=weights, **kwargs)


# --------------------------------------------------------------------------------------------------
# Reference gait
# --------------------------------------------------------------------------------------------------
_FOURIER_HARMONICS = 8
_REFERENCE_TABLE_SIZE = 1000
DEFAULT_PELVIS_TILT_RAD = math.radians(-12.0)


def _fourier_design(phase: np.ndarray, harmonics: int) -> np.ndarray:
    cols = [np.ones_like(phase)]
    for k in range(1, harmonics + 1):
        cols += [np.cos(2 * np.pi * k * phase), np.sin(2 * np.pi * k * phase)]
    return np.stack(cols, axis=1)


def _fourier_design_dphase(phase: np.ndarray, harmonics: int) -> np.ndarray:
    cols = [np.zeros_like(phase)]
    for k in range(1, harmonics + 1):
        w = 2 * np.pi * k
        cols += [-w * np.sin(w * phase), w * np.cos(w * phase)]
    return np.stack(cols, axis=1)


@dataclass
class ReferenceGait:
    """One periodic gait cycle as a smooth Fourier fit of each coordinate over the phase in [0, 1).

    ``q(phase)`` gives the coordinates of ``IMITATION_COORDS`` (m for pelvis_ty, rad otherwise);
    ``dq(phase)`` their time derivative (per second) from the analytic derivative of the fit.
    """

    coef: np.ndarray  # (2K+1, len(IMITATION_COORDS)) Fourier coefficients over phase
    period_s: float  # stride time
    speed_m_s: float  # forward pelvis speed the reference was recorded at
    source: str = ""

    def __post_init__(self) -> None:
        n = _REFERENCE_TABLE_SIZE
        ph = np.arange(n + 1) / n
        self._q_table = _fourier_design(ph, self.harmonics) @ self.coef
        self._dq_table = (_fourier_design_dphase(ph, self.harmonics) @ self.coef) / self.period_s

    def q(self, phase: float | np.ndarray) -> np.ndarray:
        """Coordinates at ``phase`` (scalar -> (8,), array (N,) -> (N, 8))."""
        ph = np.asarray(phase, dtype=np.float64) % 1.0
        out = _fourier_design(np.atleast_1d(ph), self.harmonics) @ self.coef
        return out if ph.ndim else out[0]

    def dq(self, phase: float | np.ndarray) -> np.ndarray:
        """Time derivatives (per s) at ``phase``: d/dphase of the fit divided by the stride time."""
        ph = np.asarray(phase, dtype=np.float64) % 1.0
        out = (_fourier_design_dphase(np.atleast_1d(ph), self.harmonics) @ self.coef) / self.period_s
        return out if ph.ndim else out[0]

    @property
    def harmonics(self) -> int:
        return (self.coef.shape[0] - 1) // 2

    def lookup(self, phase: float) -> tuple[np.ndarray, np.ndarray]:
        """Fast (q, dq) at ``phase`` by linear interpolation in a 1000-point table (per-step use)."""
        x = (phase % 1.0) * _REFERENCE_TABLE_SIZE
        i = int(x)
        f = x - i
        q = self._q_table[i] + f * (self._q_table[i + 1] - self._q_table[i])
        dq = self._dq_table[i] + f * (self._dq_table[i + 1] - self._dq_table[i])
        return q, dq


def fit_reference(
    samples: dict[str, np.ndarray], period_s: float, speed_m_s: float, source: str,
    harmonics: int = _FOURIER_HARMONICS,
) -> ReferenceGait:
    """Fit one uniformly sampled gait cycle (``samples[coord]``, N values each; the sample after the last
    would repeat the first) with a periodic Fourier series. ``pelvis_ty`` must already be present."""
    n = len(next(iter(samples.values())))
    if n < 2 * harmonics + 1:
        raise ValueError(f"{source}: {n} samples per cycle are too few for a {harmonics}-harmonic fit "
                         f"(need at least {2 * harmonics + 1})")
    phase = np.arange(n) / n
    a = _fourier_design(phase, harmonics)
    y = np.stack([np.asarray(samples[c], dtype=np.float64) for c in IMITATION_COORDS], axis=1)
    if not np.all(np.isfinite(y)):
        bad = [c for c in IMITATION_COORDS if not np.all(np.isfinite(samples[c]))]
        raise ValueError(f"{source}: non-finite values in column(s) {bad}")
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    return ReferenceGait(coef=coef, period_s=float(period_s), speed_m_s=float(speed_m_s), source=source)


def _header_metadata(lines: list[str]) -> dict[str, str]:
    meta = {}
    for line in lines:
        body = line.lstrip("#").strip()
        if ":" in body and line.startswith("#"):
            key, _, value = body.partition(":")
            meta[key.strip().lower()] = value.strip()
        elif "=" in body and " " not in body.split("=")[0]:  # OpenSim storage header, e.g. inDegrees=yes
            key, _, value = body.partition("=")
            meta[key.strip().lower()] = value.strip()
    return meta


def _read_reference_csv(path: Path) -> tuple[dict[str, np.ndarray], float, Optional[float]]:
    text = path.read_text()
    lines = text.splitlines()
    header_lines = [ln for ln in lines if ln.startswith("#")]
    body = [ln for ln in lines if ln.strip() and not ln.startswith("#")]
    # OpenSim storage files carry a header block ending in 'endheader'; bare key=value lines also count.
    if any(ln.strip().lower() == "endheader" for ln in body):
        end = [i for i, ln in enumerate(body) if ln.strip().lower() == "endheader"][0]
        header_lines += body[:end]
        body = body[end + 1:]
    while body and "=" in body[0] and "," not in body[0]:
        header_lines.append(body.pop(0))
    if not body:
        raise ValueError(f"{path}: no data rows")
    delimiter = "," if "," in body[0] else None
    names = [c.strip() for c in (body[0].split(",") if delimiter else body[0].split())]
    try:
        data = np.loadtxt(io.StringIO("\n".join(body[1:])), delimiter=delimiter, ndmin=2)
    except ValueError as exc:
        raise ValueError(f"{path}: could not parse the numeric rows ({exc})") from exc
    if data.shape[1] != len(names):
        raise ValueError(f"{path}: header has {len(names)} columns but rows have {data.shape[1]}")
    cols = {n: data[:, i] for i, n in enumerate(names)}
    if "time" not in cols:
        raise ValueError(f"{path}: missing column 'time' (s); columns found: {names}")
    meta = _header_metadata(header_lines)
    degrees = meta.get("indegrees", "no").lower() == "yes" or meta.get("units", "").lower().startswith("deg")
    t = cols.pop("time")
    if len(t) < 2 or not np.all(np.diff(t) > 0):
        raise ValueError(f"{path}: 'time' must increase monotonically")
    period = float((t[-1] - t[0]) * len(t) / (len(t) - 1))
    if degrees:
        cols = {k: (v if k in ("pelvis_ty", "pelvis_tx", "pelvis_tz") else np.deg2rad(v)) for k, v in cols.items()}
    speed = float(meta["speed_m_s"]) if "speed_m_s" in meta else None
    if speed is None and "pelvis_tx" in cols:
        speed = float(abs(np.polyfit(t, cols["pelvis_tx"], 1)[0]))
    return cols, period, speed


def _read_reference_npz(path: Path) -> tuple[dict[str, np.ndarray], float, Optional[float]]:
    # MyoAssist stores its series and metadata as pickled dicts; only load files you trust.
    with np.load(path, allow_pickle=True) as z:
        keys = set(z.files)
        if "series_data" in keys:
            series = z["series_data"].item()
            meta = z["metadata"].item() if "metadata" in keys else {}
        else:  # flat layout: q_<joint>, dq_<joint>, sample_rate
            series = {k: z[k] for k in keys if k.startswith(("q_", "dq_"))}
            meta = {"sample_rate": float(z["sample_rate"])} if "sample_rate" in keys else {}
    if "sample_rate" not in meta:
        raise ValueError(f"{path}: missing metadata.sample_rate (Hz)")
    rate = float(meta["sample_rate"])
    cols = {k[2:]: np.asarray(v, dtype=np.float64) for k, v in series.items() if k.startswith("q_")}
    if not cols:
        raise ValueError(f"{path}: series_data has no q_<joint> arrays")
    n = len(next(iter(cols.values())))
    speed = None
    if "dq_pelvis_tx" in series:
        speed = float(abs(np.mean(series["dq_pelvis_tx"])))
    elif "speed_m_s" in meta:
        speed = float(meta["speed_m_s"])
    return cols, n / rate, speed


def load_reference(path: str | os.PathLike | None = None, model: Optional[mujoco.MjModel] = None) -> ReferenceGait:
    """Load one gait cycle from ``path`` (default ``assets/reference_gait.csv``).

    Accepted: a CSV (or OpenSim .mot/.sto) with a ``time`` column (s) and OpenSim coordinate names, angles in
    rad (deg if the header says ``inDegrees=yes`` or ``# units: degrees``); or a MyoAssist-style ``.npz``
    (``series_data`` with ``q_<coord>`` in rad, ``metadata.sample_rate`` in Hz). Required coordinates:
    hip_flexion, knee_angle, ankle_angle, both sides, in the model's signs (knee flexion negative).
    Optional: ``pelvis_ty`` (root height, m; derived by forward kinematics of ``model`` when absent, see
    ``reference_root_height``), ``pelvis_tilt`` (rad; default a constant -12 deg anterior tilt), the speed
    (``# speed_m_s:`` header, ``pelvis_tx`` slope or ``dq_pelvis_tx`` mean; if absent the reference is assumed
    to be at the target speed, rho = 1).
    """
    p = Path(path) if path is not None else DEFAULT_REFERENCE
    if not p.exists():
        raise FileNotFoundError(f"reference gait file not found: {p}")
    if p.suffix.lower() == ".npz":
        cols, period, speed = _read_reference_npz(p)
    elif p.suffix.lower() in (".csv", ".mot", ".sto", ".txt"):
        cols, period, speed = _read_reference_csv(p)
    else:
        raise ValueError(f"{p}: unknown reference format {p.suffix!r}; use .csv, .mot, .sto or .npz")
    missing = [c for c in REQUIRED_REFERENCE_COORDS if c not in cols]
    if missing:
        raise ValueError(f"{p}: missing column(s) {missing}; required: {list(REQUIRED_REFERENCE_COORDS)}")
    n = len(cols[REQUIRED_REFERENCE_COORDS[0]])
    samples = {c: cols[c] for c in REQUIRED_REFERENCE_COORDS}
    samples["pelvis_tilt"] = cols.get("pelvis_tilt", np.full(n, DEFAULT_PELVIS_TILT_RAD))
    if speed is None:
        warnings.warn(f"{p}: no reference speed given; assuming the target speed (rho = 1)", stacklevel=2)
        speed = TARGET_SPEED_M_S
    if "pelvis_ty" in cols:
        samples["pelvis_ty"] = cols["pelvis_ty"]
    else:
        samples["pelvis_ty"] = np.zeros(n)
        provisional = fit_reference(samples, period, speed, str(p))
        samples["pelvis_ty"] = reference_root_height(model if model is not None else cached_model(False),
                                                     provisional, n)
    return fit_reference(samples, period, speed, str(p))


# --------------------------------------------------------------------------------------------------
# Model
# --------------------------------------------------------------------------------------------------
@contextlib.contextmanager
def _quiet_attach_warning():
    """myo-sim's load_spec attaches with an empty prefix; MuJoCo's default handler would print that warning
    and write MUJOCO_LOG.TXT into the working directory on every build. Drop that one message only."""
    previous = mujoco.get_mju_user_warning()

    def handler(msg: str) -> None:
        if "empty prefix" not in msg:
            warnings.warn(f"MuJoCo: {msg}", stacklevel=2)

    mujoco.set_mju_user_warning(handler)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*empty prefix.*")
            yield
    finally:
        mujoco.set_mju_user_warning(previous)


def _load_human_spec() -> mujoco.MjSpec:
    with _quiet_attach_warning():
        return myo_sim.load_spec("myolegs26")


MODEL_CACHE_VAR = "SMAT_MODEL_CACHE"  # the folder of compiled models; "0" compiles every time


def model_cache_path(exo_attached: bool, leg_self_collision: bool = True) -> Optional[Path]:
    """Where ``build_model`` keeps this model compiled (an MJB file), or None when ``$SMAT_MODEL_CACHE`` is 0.

    Compiling from the spec takes ~2 s of CPU (mostly MuJoCo deleting ~1,100 unused elements one by one), paid
    by every process that builds an env: each training start, each env worker, each evaluation. The file name
    is a hash of everything the compiled model depends on: MuJoCo's version, this file (build_model's code),
    assets/ and myo_sim's model files, and the two switches; anything else changed, a new file is compiled.
    Default folder: ``$XDG_CACHE_HOME/smat`` (``~/.cache/smat``)."""
    where = os.environ.get(MODEL_CACHE_VAR, "")
    if where == "0":
        return None
    folder = Path(where) if where else Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "smat"
    key = hashlib.sha256(f"mujoco {mujoco.__version__} exo {bool(exo_attached)} legs {bool(leg_self_collision)} "
                         f"{_model_sources_digest()}".encode())
    return folder / f"model_{key.hexdigest()[:24]}.mjb"


@functools.lru_cache(maxsize=1)
def _model_sources_digest() -> str:
    """The hash of the files a compiled model depends on (this file, assets/, myo_sim's package), once per process:
    every model variant's cache key shares it."""
    key = hashlib.sha256(Path(__file__).read_bytes())
    for root in (ASSETS_DIR, Path(myo_sim.__file__).resolve().parent):
        for f in sorted(p for p in root.rglob("*") if p.is_file() and "__pycache__" not in p.parts):
            key.update(f"{f.relative_to(root)} {f.stat().st_size}".encode())
            if f.suffix in (".py", ".xml"):  # the meshes are large: their names and sizes stand for them
                key.update(f.read_bytes())
    return key.hexdigest()


def build_model(exo_attached: bool, leg_self_collision: bool = True) -> mujoco.MjModel:
    """The compiled model of ``compile_model``, read from its MJB file when one is cached (``model_cache_path``).

    A file that cannot be read is compiled again; one that cannot be written (a read-only home) is not kept."""
    path = model_cache_path(exo_attached, leg_self_collision)
    if path is not None and path.is_file():
        try:
            return mujoco.MjModel.from_binary_path(str(path))
        except (ValueError, OSError):  # a truncated or foreign file: compile below and replace it
            pass
    model = compile_model(exo_attached, leg_self_collision)
    if path is not None:
        mjb = np.empty(mujoco.mj_sizeModel(model), dtype=np.uint8)
        mujoco.mj_saveModel(model, None, mjb)
        try:  # atomic: env workers starting together never read a half-written file
            atomic_write(path, lambda f: f.write(mjb.tobytes()))
        except OSError:
            pass
    return model


def compile_model(exo_attached: bool, leg_self_collision: bool = True) -> mujoco.MjModel:
    """Compile myolegs26 with a walkable scene and, if ``exo_attached``, the hip exoskeleton.

    Scene fix (SPEC Sec. 2): the shipped floor plane sits at z = -0.4 and the model stands on an invisible
    collision cylinder; both visual backdrop meshes and the cylinder are removed and the floor moved to z = 0.
    The exo actuators ``exo_hip_flexion_r/l`` are joint motors on ``hip_flexion_r/l`` with ctrl in [-1, 1]
    and gear 1; ``SmatEnv`` sets the gear to the stage's ``tau_max``.
    ``leg_self_collision=False`` removes every leg-against-leg contact (StageConfig.leg_self_collision).
    """
    spec = _load_human_spec()
    if not leg_self_collision:
        # the explicit right-against-left pairs, and the dynamic twins that contype/conaffinity 1/1 would
        # generate: leg geoms get contype 2, which meets the floor's conaffinity 1 but not each other's.
        for pair in list(spec.pairs):
            spec.delete(pair)
        for geom in spec.geoms:
            if geom.name != "floor" and geom.contype == 1 and geom.conaffinity == 1:
                geom.contype = 2
    for geom in list(spec.worldbody.geoms):
        if geom.name != "floor":
            spec.delete(geom)
    spec.geom("floor").pos = [0.0, 0.0, 0.0]
    # Of the 784 sites only the muscle via-points and sensor sites are used (the rest are leftovers of the
    # full-body model); their poses are recomputed every substep, so dropping them is ~12 % faster.
    used_sites = {w.target.name for t in spec.tendons for w in t.path if w.type == mujoco.mjtWrap.mjWRAP_SITE}
    used_sites |= {w.sidesite.name for t in spec.tendons for w in t.path if w.sidesite is not None}
    used_sites |= {s.objname for s in spec.sensors if s.objtype == mujoco.mjtObj.mjOBJ_SITE}
    for site in list(spec.sites):
        if site.name not in used_sites:
            spec.delete(site)
    # The backdrop's mesh, material and texture assets are unused now; dropping them halves the model.
    for kind, names in ((spec.mesh, ("logo", "meshscene")), (spec.material, ("matscene", "matlogo")),
                        (spec.texture, ("textscene", "textlogo"))):
        for name in names:
            element = kind(name)
            if element is not None:
                spec.delete(element)
    if exo_attached:
        exo = mujoco.MjSpec.from_file(str(EXO_XML))
        with _quiet_attach_warning():  # the device's names are unique already: no prefix
            for parent, body in (("pelvis", "exo_frame"), ("femur_r", "exo_thigh_r"), ("femur_l", "exo_thigh_l")):
                spec.body(parent).add_frame().attach_body(exo.body(body), "", "")
        for side, name in zip("rl", EXO_ACTUATORS):
            act = spec.add_actuator(name=name, target=f"hip_flexion_{side}", trntype=mujoco.mjtTrn.mjTRN_JOINT)
            act.gear[0] = 1.0
            act.ctrlrange = [-1.0, 1.0]
            act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    # Sparse constraint Jacobians: numerically the same solution, measurably faster for this model than
    # the dense form MuJoCo's "auto" picks below nv = 60 (bench/bench_env.py).
    spec.option.jacobian = mujoco.mjtJacobian.mjJAC_SPARSE
    with _quiet_attach_warning():
        return spec.compile()


_MODEL_CACHE: dict[tuple[bool, float, bool], mujoco.MjModel] = {}


def cached_model(exo_attached: bool, tau_max_nm: float = 0.0, leg_self_collision: bool = True) -> mujoco.MjModel:
    """The compiled model with the exo gear set to ``tau_max_nm``, compiled once per process (~1 s).

    Envs of one process with the same (exo_attached, tau_max_nm) share this object: stepping many envs
    against one model keeps its arrays in cache (a private copy per env measured ~20 % slower with 16
    envs per core). Treat it as read-only.
    """
    key = (bool(exo_attached), float(tau_max_nm), bool(leg_self_collision))
    if key not in _MODEL_CACHE:
        base = next((m for (exo, _, legs), m in _MODEL_CACHE.items() if (exo, legs) == (key[0], key[2])), None)
        model = copy.deepcopy(base) if base is not None else build_model(key[0], key[2])
        if key[0]:
            for name in EXO_ACTUATORS:
                model.actuator_gear[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name), 0] = key[1]
        elif key[1] != 0.0:
            raise ValueError("tau_max_nm needs exo_attached=True")
        _MODEL_CACHE[key] = model
    return _MODEL_CACHE[key]


class _Kinematics:
    """Name -> address lookups and the reference-pose setter shared by the env and the reference tools."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        jid = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)  # noqa: E731
        self.qadr = lambda n: int(model.jnt_qposadr[jid(n)])  # noqa: E731
        self.dadr = lambda n: int(model.jnt_dofadr[jid(n)])  # noqa: E731
        # Dependent joints: q1 = c0 + c1 q2 + c2 q2^2 + c3 q2^3 + c4 q2^4 (mjEQ_JOINT polynomial couplings).
        self.couplings = [
            (int(model.jnt_qposadr[model.eq_obj1id[i]]), int(model.jnt_qposadr[model.eq_obj2id[i]]),
             model.eq_data[i, :5].copy())
            for i in range(model.neq) if model.eq_type[i] == mujoco.mjtEq.mjEQ_JOINT
        ]
        self.ref_qadr = np.array([self.qadr(c) for c in REQUIRED_REFERENCE_COORDS])
        self.ref_dadr = np.array([self.dadr(c) for c in REQUIRED_REFERENCE_COORDS])
        self.foot_vertices = {}
        for side, names in FOOT_GEOMS.items():
            verts = []
            for name in names:
                g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
                mesh = model.geom_dataid[g]
                adr, num = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
                verts.append((g, model.mesh_vert[adr:adr + num].copy()))
            self.foot_vertices[side] = verts

    def set_coupled(self, qpos: np.ndarray) -> None:
        for dep, ind, c in self.couplings:
            x = qpos[ind]
            qpos[dep] = c[0] + x * (c[1] + x * (c[2] + x * (c[3] + x * c[4])))

    def set_reference_pose(self, data: mujoco.MjData, q_ref: np.ndarray, root_height: float) -> None:
        """Upright pelvis at ``pelvis_tilt``, reference hip/knee/ankle angles, other joints 0, dependents set."""
        qpos = data.qpos
        qpos[:] = self.model.qpos0
        qpos[0:3] = (0.0, 0.0, root_height)
        tilt = q_ref[1]
        # Rotation about the pelvis's right axis, which is world -x (pelvis x = world -y forward).
        qpos[3:7] = (math.cos(tilt / 2), -math.sin(tilt / 2), 0.0, 0.0)
        qpos[self.ref_qadr] = q_ref[2:]
        self.set_coupled(qpos)

    def foot_min_height(self, data: mujoco.MjData, side: str) -> float:
        """Lowest world z of the collision mesh vertices of one foot (calcaneus + toes)."""
        z = math.inf
        for g, v in self.foot_vertices[side]:
            z = min(z, float((data.geom_xpos[g][2] + v @ data.geom_xmat[g].reshape(3, 3)[2]).min()))
        return z


def reference_root_height(model: mujoco.MjModel, ref: ReferenceGait, n: int) -> np.ndarray:
    """Root (pelvis) height at ``n`` phases so that the lowest foot-mesh vertex just touches the floor
    (z = 0) in the reference pose: the kinematically consistent pelvis_ty for a reference without one."""
    kin = _Kinematics(model)
    data = mujoco.MjData(model)
    out = np.empty(n)
    for i in range(n):
        kin.set_reference_pose(data, ref.q(i / n), 0.0)
        mujoco.mj_kinematics(model, data)
        out[i] = -min(kin.foot_min_height(data, "r"), kin.foot_min_height(data, "l"))
    return out


# --------------------------------------------------------------------------------------------------
# The environment
# --------------------------------------------------------------------------------------------------
# The observation layouts (HUMAN_OBS_LAYOUT, CRITIC_OBS_LAYOUT, their sizes) are in smat.spec, imported above.


# π_h's action -> the 26 muscle excitations the env receives. One map for every consumer of π_h (the stage
# scripts' rollouts, the frozen human of Stages 3-4, evaluate.py's deterministic policy), recorded in each
# checkpoint's args as ``human_excitation``:
#   "clip":    the Gaussian sample itself; the env clips it into [0, 1] (the paper is silent; PPO's
#              log-probability is of the unclipped sample). At the initial std 0.37, 27 % of the samples clip.
#   "sigmoid": 1 / (1 + exp(-5 (a - 0.5))), MyoSuite's map: nothing clips, the log-probability of the
#              Gaussian sample a is exact for PPO's ratio (the map's Jacobian does not depend on the policy),
#              and a quiet muscle receives little noise (slope 5 e (1 - e) at excitation e).
HUMAN_EXCITATION_MAPS = ("clip", "sigmoid")

_SIGMOID_SLOPE, _SIGMOID_CENTRE = 5.0, 0.5


def muscle_excitation(action, human_excitation: str):
    """π_h's action (a torch tensor, last axis the 26 muscles) -> excitations in [0, 1]."""
    if human_excitation == "clip":
        return action.clamp(0.0, 1.0)  # what the env's own clipping would do: trajectories bitwise the same
    if human_excitation == "sigmoid":
        return (_SIGMOID_SLOPE * (action - _SIGMOID_CENTRE)).sigmoid()
    raise ValueError(f"human_excitation must be one of {HUMAN_EXCITATION_MAPS}, got {human_excitation!r}")


def action_for_excitation(excitation: float, human_excitation: str) -> float:
    """The action that ``muscle_excitation`` maps to ``excitation`` (in (0, 1)): π_h's initial output bias."""
    if human_excitation == "clip":
        return float(excitation)
    if human_excitation == "sigmoid":
        if not 0.0 < excitation < 1.0:
            raise ValueError(f"a sigmoid excitation is in (0, 1), got {excitation}")
        return _SIGMOID_CENTRE + math.log(excitation / (1.0 - excitation)) / _SIGMOID_SLOPE
    raise ValueError(f"human_excitation must be one of {HUMAN_EXCITATION_MAPS}, got {human_excitation!r}")


def layout_slices(layout: tuple[tuple[str, int], ...]) -> dict[str, slice]:
    """Name -> slice of each quantity in an observation laid out as ``layout`` ((name, size), ...)."""
    out, start = {}, 0
    for name, size in layout:
        out[name] = slice(start, start + size)
        start += size
    return out


class SmatEnv(gym.Env):
    """One human (with or without the hip exo) walking on flat ground at 50 Hz.

    Observation (dict of float32):
      * ``"human"``: ``HUMAN_OBS_LAYOUT`` (145): the 12 ``BODY_JOINTS`` angles and velocities, root height,
        root quaternion, root linear (world) and angular (local) velocity, the 26 muscle activations,
        normalized lengths (m), velocities (m/s) and forces (/peak isometric force), the 4 foot touch forces
        in body weights and the gait phase as (sin, cos). Stage 4 appends the current normalized exo
        torques [u_r, u_l] (the commands applied during the last step): 147.
      * ``"exo"``: the 18 numbers of ``EXO_OBS_LAYOUT`` (also in Stages 1-2, with zero actions).
      * ``"critic"``: the full system state for the shared critic, 169 in every stage: the human part (145),
        the exo part (18), tau_max / 25 N m, exo attached (0/1), the passive exo abduction angles and rates
        (zero without exo).
    Action: one Box, 26 muscle excitations in [0, 1] then, with the exo attached, [u_r, u_l] in [-1, 1].
    Out-of-range values are clipped; NaN/inf or a wrong shape raise ValueError.
    Reset: reference-state initialisation at a uniformly random phase (``options={"phase": x}`` fixes it).
    Termination: root height below ``fall_height_m``, an imitated angle ``max_joint_error_rad`` off the
    reference, or (once ``speed_window_s`` has passed) a mean forward speed over that window below
    ``min_mean_speed_m_s``. Truncation: ``max_episode_steps``. ``info["metrics"]``: ``METRICS``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1.0 / CONTROL_DT_S))}

    def __init__(self, config: StageConfig, render_mode: Optional[str] = None,
                 render_size: tuple[int, int] = (480, 640), data: Optional[mujoco.MjData] = None) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.config = config
        self.render_mode = render_mode
        self._render_size = render_size
        self._renderer: Optional[mujoco.Renderer] = None
        self.model = cached_model(config.exo_attached, config.tau_max_nm, bool(config.leg_self_collision))
        # ``data`` lets the vector env's sub-envs of one process share one MjData (see _EnvBatch).
        self.data = data if data is not None else mujoco.MjData(self.model)
        m = self.model
        if abs(m.opt.timestep - SIM_TIMESTEP_S) > 1e-12:
            raise RuntimeError(f"model timestep {m.opt.timestep} != {SIM_TIMESTEP_S}")
        self.kin = _Kinematics(m)
        self.reference = load_reference(config.reference_path, model=m)
        self.rho = config.target_speed_m_s / self.reference.speed_m_s
        self.body_weight_n = float(m.body_subtreemass[0] - self._exo_mass()) * GRAVITY_M_S2

        act_id = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n)  # noqa: E731
        if [act_id(n) for n in MUSCLES] != list(range(N_MUSCLES)):
            raise RuntimeError("myolegs26 actuator order differs from smat_env.MUSCLES")
        self.hip_muscle_idx = np.array([MUSCLES.index(n) for n in HIP_MUSCLES])
        self.muscle_peak_force = np.abs(m.actuator_gainprm[:N_MUSCLES, 2]).copy()
        self.body_qadr = np.array([self.kin.qadr(j) for j in BODY_JOINTS])
        self.body_dadr = np.array([self.kin.dadr(j) for j in BODY_JOINTS])
        self.hip_qadr = np.array([self.kin.qadr("hip_flexion_r"), self.kin.qadr("hip_flexion_l")])
        self.hip_dadr = np.array([self.kin.dadr("hip_flexion_r"), self.kin.dadr("hip_flexion_l")])
        sadr = lambda n: int(m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, n)])  # noqa: E731
        self.touch_adr = np.array([sadr(n) for n in FOOT_TOUCH_SENSORS])
        self.limit_adr = np.array([sadr(n) for n in JOINT_LIMIT_SENSORS])
        if config.exo_attached:
            self.exo_act_idx = np.array([act_id(n) for n in EXO_ACTUATORS])
            self.abd_qadr = np.array([self.kin.qadr(j) for j in EXO_ABDUCTION_JOINTS])
            self.abd_dadr = np.array([self.kin.dadr(j) for j in EXO_ABDUCTION_JOINTS])
        self.n_exo = 2 if config.exo_attached else 0

        # Per-coordinate imitation weights (IMITATION_COORDS order), hip flexion zeroed in Stages 3-4.
        def coord_weights(per_joint: dict[str, float]) -> np.ndarray:
            w = []
            for c in IMITATION_COORDS:
                key = c if c.startswith("pelvis") else c.rsplit("_", 1)[0]
                if key not in per_joint:
                    raise ValueError(f"imitation weights lack {key!r}; got {sorted(per_joint)}")
                w.append(0.0 if (key == "hip_flexion" and not config.hip_imitation) else per_joint[key])
            return np.array(w)

        self.w_qpos = coord_weights(config.qpos_joint_weights)
        self.w_qvel = coord_weights(config.qvel_joint_weights)
        self.weights = dict(config.weights)
        if config.exo_reward == "none" and self.weights["r_exo"] != 0:
            raise ValueError("r_exo has a weight but exo_reward='none'")
        self._w = np.array([self.weights[k] for k in REWARD_TERMS])
        self._angle_idx = np.arange(1, len(IMITATION_COORDS))  # all but pelvis_ty

        hdim = HUMAN_OBS_DIM + (2 if config.human_obs_exo_torque else 0)
        self.observation_space = spaces.Dict({
            "human": spaces.Box(-np.inf, np.inf, (hdim,), np.float32),
            "exo": spaces.Box(-np.inf, np.inf, (EXO_OBS_DIM,), np.float32),
            "critic": spaces.Box(-np.inf, np.inf, (CRITIC_OBS_DIM,), np.float32),
        })
        low = np.r_[np.zeros(N_MUSCLES), -np.ones(self.n_exo)].astype(np.float32)
        high = np.ones(N_MUSCLES + self.n_exo, dtype=np.float32)
        self.action_space = spaces.Box(low, high, dtype=np.float32)

        self.human_obs_layout = HUMAN_OBS_LAYOUT + (HUMAN_OBS_EXO_TORQUE_LAYOUT if config.human_obs_exo_torque else ())
        self._human_slices = list(layout_slices(self.human_obs_layout).items())
        self._critic_slices = list(layout_slices(CRITIC_OBS_LAYOUT).items())
        self._obs_h = np.zeros(hdim)
        self._obs_c = np.zeros(CRITIC_OBS_DIM)
        self._critic_const = {"tau_max_frac": config.tau_max_nm / TAU_MAX_PEAK_NM,
                              "exo_attached": float(config.exo_attached)}
        # applied torque / (u x config tau_max): the config's exo_torque_scale (the zero-torque controls), then the
        # device switch (set_exo_torque_scale)
        self._torque_scale = float(config.exo_torque_scale)
        self._no_abduction = np.zeros(2)
        self.exo_history = ExoObsHistory()
        self._u = np.zeros(2)
        self._u_prev = np.zeros(2)
        self._ctrl = np.zeros(m.nu)
        self._action_low = low.astype(np.float64)
        self._act_prev = np.zeros(m.na)
        self._phase0 = 0.0
        self._t = 0
        # forward root position (world -y, m) over the last speed window, for the slow-walking termination
        self._speed_window = max(1, int(round(config.speed_window_s / CONTROL_DT_S)))
        self._fwd_pos = np.zeros(self._speed_window + 1)

    def _exo_mass(self) -> float:
        if not self.config.exo_attached:
            return 0.0
        return float(sum(self.model.body_subtreemass[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, b)]
                         for b in ("exo_frame", "exo_thigh_r", "exo_thigh_l")))

    # ---- gait phase ---------------------------------------------------------------------------------
    @property
    def phase(self) -> float:
        """Reference gait phase in [0, 1) of the current state (advances dt / period per step)."""
        return (self._phase0 + self._t * CONTROL_DT_S / self.reference.period_s) % 1.0

    # ---- Gymnasium API ------------------------------------------------------------------------------
    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        super().reset(seed=seed)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        phase = float(options["phase"]) % 1.0 if options and "phase" in options else float(self.np_random.random())
        self._phase0, self._t = phase, 0
        q_ref, dq_ref = self.reference.lookup(phase)
        self.kin.set_reference_pose(d, q_ref, q_ref[0])
        if self.config.start_offset_rad:
            d.qpos[self.kin.ref_qadr] += self.config.start_offset_rad
        # Reference velocities, scaled by rho like the r_qvel target; forward root speed v*.
        d.qvel[:] = 0.0
        d.qvel[self.kin.ref_dadr] = self.rho * dq_ref[2:]
        d.qvel[1] = -self.config.target_speed_m_s
        d.qvel[2] = self.rho * dq_ref[0]
        d.qvel[3] = -self.rho * dq_ref[1]  # pelvis tilt rate about world -x
        mujoco.mj_forward(m, d)
        self._u[:] = 0.0
        self._u_prev[:] = 0.0
        self._act_prev[:] = d.act
        self.exo_history.reset(*d.qpos[self.hip_qadr], *d.qvel[self.hip_dadr])
        self._fwd_pos[:] = -d.qpos[1]
        return self._observation(), {"phase": phase}

    @property
    def applied_torque_scale(self) -> float:
        """The exo torque applied per unit of u x ``config.tau_max_nm`` in the coming steps (1 as commanded, 0
        switched off)."""
        return self._torque_scale

    def set_exo_torque_scale(self, scale: float) -> None:
        """The fraction of the commanded exo torque applied from the next step on, in [0, 1] (0: the device
        switched off while worn, as after a fault; the observations and rewards still see u). Starts at the
        config's ``exo_torque_scale``."""
        if not (self.n_exo and math.isfinite(scale) and 0.0 <= scale <= 1.0):
            raise ValueError(f"exo torque scale must be in [0, 1] with the exo attached, got {scale}")
        self._torque_scale = float(scale)

    def set_weights(self, overrides: dict[str, float]) -> None:
        """Reward weights from the next step on: ``overrides`` (term -> weight) replace those terms' weights (a
        schedule of a training recipe, e.g. stage1_gait.py's effort phase); the others stay."""
        unknown = sorted(set(overrides) - set(REWARD_TERMS))
        if unknown:
            raise ValueError(f"unknown reward term(s) {', '.join(unknown)}; the terms are {', '.join(REWARD_TERMS)}")
        if not all(math.isfinite(float(v)) for v in overrides.values()):
            raise ValueError(f"reward weights must be finite, got {overrides}")
        self.weights.update({k: float(v) for k, v in overrides.items()})
        self._w = np.array([self.weights[k] for k in REWARD_TERMS])

    def _check_action(self, action: Any) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        n = N_MUSCLES + self.n_exo
        if a.shape != (n,):
            parts = "26 muscle excitations" + (" + u_r, u_l" if self.n_exo else "")
            raise ValueError(f"action has shape {a.shape}; stage {self.config.stage} expects ({n},) = {parts}")
        if not math.isfinite(a.sum()):  # cheap test first; the sum of finite values is finite unless huge
            bad = np.flatnonzero(~np.isfinite(a)).tolist()
            if bad:
                raise ValueError(f"action contains NaN or inf at indices {bad}")
        return a

    def step(self, action: Any):
        a = self._check_action(action)
        m, d = self.model, self.data
        ctrl = self._ctrl
        np.minimum(np.maximum(a, self._action_low), 1.0, out=ctrl)  # clip into the action space
        self._u_prev[:] = self._u
        if self.n_exo:
            self._u[:] = ctrl[N_MUSCLES:]
        d.ctrl[:] = ctrl
        if self._torque_scale != 1.0:  # a scaled torque: torque = u x scale x tau_max
            d.ctrl[N_MUSCLES:] *= self._torque_scale
        self._act_prev[:] = d.act
        mujoco.mj_step(m, d, nstep=FRAME_SKIP)
        self._t += 1

        self.exo_history.push_action(self._u[0], self._u[1])
        qpos, qvel = d.qpos, d.qvel
        self.exo_history.push_state(qpos[self.hip_qadr[0]], qpos[self.hip_qadr[1]],
                                    qvel[self.hip_dadr[0]], qvel[self.hip_dadr[1]])
        q_ref, dq_ref = self.reference.lookup(self.phase)
        q, dq = self._imitation_coords()
        terms = self._reward_terms(q, dq, q_ref, dq_ref)
        reward = self._reward(terms)
        angle_error = q[self._angle_idx] - q_ref[self._angle_idx]
        w = self._speed_window
        self._fwd_pos[self._t % (w + 1)] = -qpos[1]
        # mean forward speed over the last window: (x_t - x_{t-w}) / (w dt), once a full window exists
        slow = (self._t >= w and self.config.min_mean_speed_m_s > 0
                and (self._fwd_pos[self._t % (w + 1)] - self._fwd_pos[(self._t - w) % (w + 1)]) / (w * CONTROL_DT_S)
                < self.config.min_mean_speed_m_s)
        terminated = bool(qpos[2] < self.config.fall_height_m
                          or np.abs(angle_error).max() > self.config.max_joint_error_rad or slow)
        truncated = self._t >= self.config.max_episode_steps
        metrics = {"forward_speed_m_s": float(-qvel[1]),
                   "imitation_rmse_rad": math.sqrt(float(angle_error @ angle_error) / angle_error.size)}
        info = {"reward_terms": dict(zip(REWARD_TERMS, terms)), "reward_weights": dict(self.weights),
                "phase": self.phase, "metrics": metrics}
        return self._observation(), reward, terminated, truncated, info

    # ---- rewards ------------------------------------------------------------------------------------
    def _imitation_coords(self) -> tuple[np.ndarray, np.ndarray]:
        """Current IMITATION_COORDS values and rates: root height, pelvis tilt, hip/knee/ankle angles."""
        qpos, qvel = self.data.qpos, self.data.qvel
        w, x, y, z = qpos[3], qpos[4], qpos[5], qpos[6]
        # z-component of the pelvis anterior axis R(q) @ (0, -1, 0): positive = tilted up (posterior).
        tilt = math.asin(max(-1.0, min(1.0, -2.0 * (y * z + w * x))))
        q = np.empty(len(IMITATION_COORDS))
        dq = np.empty(len(IMITATION_COORDS))
        q[0], q[1] = qpos[2], tilt
        q[2:] = qpos[self.kin.ref_qadr]
        dq[0], dq[1] = qvel[2], -qvel[3]  # tilt rate: local angular velocity about the pelvis right axis (-x)
        dq[2:] = qvel[self.kin.ref_dadr]
        return q, dq

    def _reward_terms(self, q, dq, q_ref, dq_ref) -> list[float]:
        """Every term of REWARD_TERMS, unweighted, for the transition that just happened."""
        cfg, d, dt = self.config, self.data, CONTROL_DT_S
        act = d.act[:N_MUSCLES]
        omega = d.qvel[self.hip_dadr]
        u, u_prev = self._u, self._u_prev
        if cfg.exo_reward == "stage3":
            exo = r_exo_stage3(u, omega, dt, cfg.alpha_d)
        elif cfg.exo_reward == "stage4":
            exo = r_exo_stage4(u, omega, dt, cfg.alpha, cfg.beta, cfg.lambda_s, cfg.delta, cfg.omega_s_rad_s)
        else:
            exo = 0.0
        touch = d.sensordata[self.touch_adr]
        return [
            r_fwd(-d.qvel[1], cfg.target_speed_m_s, dt),
            r_muscle(act, dt),
            r_delta_a(act, self._act_prev[:N_MUSCLES], dt),
            r_qpos(q, q_ref, self.w_qpos, dt),
            r_qvel(dq, dq_ref, self.rho, self.w_qvel, dt, cfg.qvel_kernel),
            r_hip_act(act[self.hip_muscle_idx], dt),
            exo,
            r_delta_tau(u, u_prev, dt),
            r_constraint(d.sensordata[self.limit_adr], self.body_weight_n, dt),
            r_foot(touch[0] + touch[1], touch[2] + touch[3], self.body_weight_n, dt, cfg.foot_force_threshold_bw),
        ]

    def _reward(self, terms: list[float]) -> float:
        """The team reward: sum over REWARD_TERMS of weight * term (the one place weights are applied)."""
        return float(self._w @ np.asarray(terms))

    # ---- observations -------------------------------------------------------------------------------
    def _human_obs_parts(self) -> dict[str, Any]:
        """Every quantity of ``HUMAN_OBS_LAYOUT`` (and the Stage 4 torques) by name: adding one to the
        observation is one entry in the layout and one line here."""
        d = self.data
        ph = 2.0 * math.pi * self.phase
        return {
            "joint_q": d.qpos[self.body_qadr],
            "joint_dq": d.qvel[self.body_dadr],
            "root_height": d.qpos[2],
            "root_quat": d.qpos[3:7],
            "root_lin_vel": d.qvel[0:3],
            "root_ang_vel": d.qvel[3:6],
            "muscle_act": d.act[:N_MUSCLES],
            "muscle_length": d.actuator_length[:N_MUSCLES],
            "muscle_velocity": d.actuator_velocity[:N_MUSCLES],
            "muscle_force": d.actuator_force[:N_MUSCLES] / self.muscle_peak_force,
            "foot_force_bw": d.sensordata[self.touch_adr] / self.body_weight_n,
            "phase_sin_cos": (math.sin(ph), math.cos(ph)),
            "exo_torque": self._u,
        }

    def _observation(self) -> dict[str, np.ndarray]:
        """The dict observation, each vector filled from its layout by name (``layout_slices``)."""
        parts = self._human_obs_parts()
        o, c = self._obs_h, self._obs_c
        for name, sl in self._human_slices:
            o[sl] = parts[name]
        exo = self.exo_history._obs
        attached = self.config.exo_attached
        parts.update(self._critic_const, human=o[:HUMAN_OBS_DIM], exo=exo,
                     exo_abduction_q=self.data.qpos[self.abd_qadr] if attached else self._no_abduction,
                     exo_abduction_dq=self.data.qvel[self.abd_dadr] if attached else self._no_abduction)
        for name, sl in self._critic_slices:
            c[sl] = parts[name]
        return {"human": o.astype(np.float32), "exo": exo.astype(np.float32), "critic": c.astype(np.float32)}

    # ---- rendering ----------------------------------------------------------------------------------
    def render(self) -> Optional[np.ndarray]:
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            h, w = self._render_size
            self._renderer = mujoco.Renderer(self.model, h, w)
            self._camera = mujoco.MjvCamera()
            self._camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
            self._camera.trackbodyid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "pelvis")
            self._camera.distance, self._camera.azimuth, self._camera.elevation = 3.0, 0.0, -10.0
        self._renderer.update_scene(self.data, camera=self._camera)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def make_env(stage: int, render_mode: Optional[str] = None, **overrides: Any) -> SmatEnv:
    """The env of paper stage ``stage`` (1-4); ``overrides`` replace StageConfig fields (see stage_config)."""
    return SmatEnv(stage_config(stage, **overrides), render_mode=render_mode)


# --------------------------------------------------------------------------------------------------
# Vector environment
# --------------------------------------------------------------------------------------------------
class _EnvBatch:
    """A contiguous slice of a vector env's sub-envs, stepped in one process, writing into given arrays.

    The sub-envs share one MjData and swap their integration state (mjSTATE_INTEGRATION: time, qpos, qvel,
    act, warm start, controls; ~2 kB) in and out around each step. MjStep's result depends on that state
    only, so trajectories are bitwise those of separate MjData objects, while one working set stays in
    cache instead of 16 (measured ~20 % more steps/s per core with 16 sub-envs).

    Autoreset is same-step: when a sub-env terminates or truncates, its final observation is written to the
    ``final_*`` buffers, the env is reset immediately, and the returned observation is the new episode's
    first one. ``reward``/``terminated``/``truncated``/``terms`` describe the transition that just ended.
    """

    _STATE = mujoco.mjtState.mjSTATE_INTEGRATION

    def __init__(self, config: StageConfig, lo: int, hi: int, bufs: dict[str, np.ndarray]) -> None:
        self.lo, self.hi = lo, hi
        model = cached_model(config.exo_attached, config.tau_max_nm, bool(config.leg_self_collision))
        self.data = mujoco.MjData(model)
        self.envs = [SmatEnv(config, data=self.data) for _ in range(lo, hi)]
        if any(env.model is not model for env in self.envs):  # one MjData is shared: it must fit their model
            raise RuntimeError("_EnvBatch: the sub-envs' model differs from the shared MjData's")
        self.model = model
        self.states = np.zeros((hi - lo, mujoco.mj_stateSize(model, self._STATE)))
        self.b = bufs
        self._ep_return = np.zeros(hi - lo)
        self._ep_len = np.zeros(hi - lo, dtype=np.int64)
        self._ep_terms = np.zeros((hi - lo, len(REWARD_TERMS)))
        self._ep_metrics = np.zeros((hi - lo, len(METRICS)))

    def _swap_in(self, k: int) -> None:
        mujoco.mj_setState(self.model, self.data, self.states[k], self._STATE)

    def _swap_out(self, k: int) -> None:
        mujoco.mj_getState(self.model, self.data, self.states[k], self._STATE)

    def _write_obs(self, kind: str, i: int, obs: dict[str, np.ndarray]) -> None:
        for key in ("human", "exo", "critic"):
            self.b[f"{kind}_{key}"][i] = obs[key]

    def reset(self, seeds: list[Optional[int]]) -> None:
        for k, env in enumerate(self.envs):
            obs, _ = env.reset(seed=seeds[k])
            self._swap_out(k)
            self._write_obs("obs", self.lo + k, obs)
        self._ep_return[:] = 0.0
        self._ep_len[:] = 0
        self._ep_terms[:] = 0.0
        self._ep_metrics[:] = 0.0

    def step(self) -> None:
        b = self.b
        for k, env in enumerate(self.envs):
            i = self.lo + k
            self._swap_in(k)
            obs, rew, term, trunc, info = env.step(b["actions"][i])
            terms = list(info["reward_terms"].values())
            b["reward"][i], b["terminated"][i], b["truncated"][i] = rew, term, trunc
            b["terms"][i] = terms
            metrics = list(info["metrics"].values())
            b["metrics"][i] = metrics
            self._ep_return[k] += rew
            self._ep_len[k] += 1
            self._ep_terms[k] += terms
            self._ep_metrics[k] += metrics
            done = term or trunc
            b["done"][i] = done
            if done:
                self._write_obs("final", i, obs)
                b["ep_return"][i], b["ep_length"][i] = self._ep_return[k], self._ep_len[k]
                b["ep_terms"][i] = self._ep_terms[k]
                b["ep_metrics"][i] = self._ep_metrics[k] / self._ep_len[k]  # per-episode means
                self._ep_return[k], self._ep_len[k], self._ep_terms[k] = 0.0, 0, 0.0
                self._ep_metrics[k] = 0.0
                obs, _ = env.reset()
            self._swap_out(k)
            self._write_obs("obs", i, obs)

    def set_weights(self, overrides: dict[str, float]) -> None:
        for env in self.envs:
            env.set_weights(overrides)

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _buffer_specs(num_envs: int, hdim: int, adim: int) -> dict[str, tuple[tuple[int, ...], Any]]:
    specs: dict[str, tuple[tuple[int, ...], Any]] = {
        "actions": ((num_envs, adim), np.float64),
        "reward": ((num_envs,), np.float64), "terminated": ((num_envs,), np.bool_),
        "truncated": ((num_envs,), np.bool_), "done": ((num_envs,), np.bool_),
        "terms": ((num_envs, len(REWARD_TERMS)), np.float64),
        "ep_return": ((num_envs,), np.float64), "ep_length": ((num_envs,), np.int64),
        "ep_terms": ((num_envs, len(REWARD_TERMS)), np.float64),
        "metrics": ((num_envs, len(METRICS)), np.float64), "ep_metrics": ((num_envs, len(METRICS)), np.float64),
    }
    for kind in ("obs", "final"):
        specs[f"{kind}_human"] = ((num_envs, hdim), np.float32)
        specs[f"{kind}_exo"] = ((num_envs, EXO_OBS_DIM), np.float32)
        specs[f"{kind}_critic"] = ((num_envs, CRITIC_OBS_DIM), np.float32)
    return specs


def _attach_buffers(shm: shared_memory.SharedMemory, specs) -> dict[str, np.ndarray]:
    bufs, offset = {}, 0
    for name, (shape, dtype) in specs.items():
        arr = np.ndarray(shape, dtype=dtype, buffer=shm.buf, offset=offset)
        bufs[name] = arr
        offset += arr.nbytes
        offset = (offset + 63) // 64 * 64
    return bufs


def _buffers_nbytes(specs) -> int:
    total = 0
    for shape, dtype in specs.values():
        total += int(np.prod(shape)) * np.dtype(dtype).itemsize
        total = (total + 63) // 64 * 64
    return total


def _worker(config: StageConfig, lo: int, hi: int, shm_name: str, specs, conn) -> None:
    # Ctrl-C reaches the whole process group: the parent decides when to stop and closes the workers
    # (a worker also ends when its pipe closes, e.g. if the parent is killed).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    shm = shared_memory.SharedMemory(name=shm_name)
    batch = None
    try:
        batch = _EnvBatch(config, lo, hi, _attach_buffers(shm, specs))
        conn.send(("ready", None))
        while True:
            cmd, arg = conn.recv()
            if cmd == "step":
                batch.step()
            elif cmd == "reset":
                batch.reset(arg)
            elif cmd == "set_weights":  # a schedule: one value for every sub-env
                getattr(batch, cmd)(arg)
            elif cmd == "close":
                break
            conn.send(("ok", None))
    except (KeyboardInterrupt, EOFError):
        pass
    except Exception as exc:  # report to the parent instead of dying silently
        try:
            conn.send(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))
        except (BrokenPipeError, OSError):
            pass
    finally:
        if batch is not None:
            batch.close()
        del batch
        shm.close()


class SmatVecEnv(VectorEnv):
    """``num_envs`` SmatEnvs stepped by ``num_workers`` processes (default: one per CPU core).

    Each worker owns a contiguous block of sub-envs and steps them in turn; actions and results travel
    through one shared-memory block, so a step costs one pipe message per worker, not per env. With
    ``num_workers=0`` everything runs in this process (same results, handy for debugging).

    Autoreset mode is ``AutoresetMode.SAME_STEP``: the step that ends an episode returns the *new* episode's
    first observation, and ``infos["final_obs"]`` (mask ``infos["_final_obs"]``) holds the observation
    that ended it. ``reward``, ``terminated`` and ``truncated`` belong to the ending transition, so GAE
    never sees a fake transition across the reset: cut the return at ``terminated`` and bootstrap
    truncated episodes from V(final_obs).

    ``infos`` per step: ``reward_terms`` (dict of arrays, the unweighted terms), ``reward_weights``,
    ``metrics`` (``METRICS``), and at episode ends ``episode`` = {``r`` return, ``l`` length,
    ``reward_terms`` per-term sums, ``metrics`` per-episode means} with mask ``_episode``.
    """

    def __init__(self, config: StageConfig, num_envs: int, seed: Optional[int] = None,
                 num_workers: Optional[int] = None) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.config = config
        self.num_envs = num_envs
        self._seed = seed
        probe = SmatEnv(config)
        self.single_observation_space = probe.observation_space
        self.single_action_space = probe.action_space
        self.reward_weights = dict(probe.weights)
        probe.close()
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}
        self.render_mode = None
        self.closed = False
        hdim = self.single_observation_space["human"].shape[0]
        adim = self.single_action_space.shape[0]
        specs = _buffer_specs(num_envs, hdim, adim)
        if num_workers is None:
            num_workers = min(num_envs, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                              else os.cpu_count() or 1)
        self.num_workers = num_workers
        self._procs: list[mp.Process] = []
        self._conns: list[Any] = []
        self._shm: Optional[shared_memory.SharedMemory] = None
        self._batch: Optional[_EnvBatch] = None
        if num_workers == 0:
            self._bufs = {n: np.zeros(s, dt) for n, (s, dt) in specs.items()}
            self._batch = _EnvBatch(config, 0, num_envs, self._bufs)
        else:
            self._shm = shared_memory.SharedMemory(create=True, size=_buffers_nbytes(specs))
            self._bufs = _attach_buffers(self._shm, specs)
            ctx = mp.get_context("spawn")  # no fork: the parent may hold torch threads
            # Close before multiprocessing's own exit hook (atexit runs last-registered first), which would
            # otherwise wait forever on workers that ignore its SIGTERM when the parent ends on an exception.
            atexit.register(_close_at_exit, weakref.ref(self))
            bounds = np.linspace(0, num_envs, num_workers + 1).round().astype(int)
            for w in range(num_workers):
                parent, child = ctx.Pipe()
                p = ctx.Process(target=_worker, args=(config, int(bounds[w]), int(bounds[w + 1]),
                                                      self._shm.name, specs, child), daemon=True)
                p.start()
                child.close()
                self._procs.append(p)
                self._conns.append(parent)
            self._wait_all()

    def _wait_all(self) -> None:
        errors = []
        for conn in self._conns:
            try:
                status, msg = conn.recv()
            except EOFError:
                status, msg = "error", "worker process died"
            if status == "error":
                errors.append(msg)
        if errors:
            self.close()
            raise RuntimeError("SmatVecEnv worker failed:\n" + "\n".join(errors))

    def _broadcast(self, cmd: str, arg_for=lambda w: None) -> None:
        if self._batch is not None:
            getattr(self._batch, cmd)(*(() if cmd == "step" else (arg_for(0),)))
            return
        for w, conn in enumerate(self._conns):
            conn.send((cmd, arg_for(w)))
        self._wait_all()

    def _obs(self, kind: str) -> dict[str, np.ndarray]:
        return {k: self._bufs[f"{kind}_{k}"].copy() for k in ("human", "exo", "critic")}

    def set_weights(self, overrides: dict[str, float]) -> None:
        """Every sub-env's reward weights (``SmatEnv.set_weights``) from the next step on; ``reward_weights``
        (the infos' ``reward_weights``) follows."""
        overrides = {k: float(v) for k, v in overrides.items()}
        self._broadcast("set_weights", lambda w: overrides)
        self.reward_weights.update(overrides)

    def reset(self, *, seed: Optional[int | list] = None, options: Optional[dict] = None):
        if options:
            raise ValueError("SmatVecEnv.reset takes no options")
        if seed is None:
            seeds = [None] * self.num_envs
        elif isinstance(seed, int):
            seeds = [seed + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"{len(seeds)} seeds for {self.num_envs} envs")
        if self._batch is not None:
            self._batch.reset(seeds)
        else:
            bounds = np.linspace(0, self.num_envs, len(self._conns) + 1).round().astype(int)
            self._broadcast("reset", lambda w: seeds[bounds[w]:bounds[w + 1]])
        return self._obs("obs"), {}

    def step(self, actions: Any):
        if hasattr(actions, "detach"):  # a torch tensor, possibly on a GPU (the learner's device)
            actions = actions.detach().cpu().numpy()
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != self.action_space.shape:
            raise ValueError(f"actions have shape {a.shape}, expected {self.action_space.shape}")
        if not np.all(np.isfinite(a)):
            rows = sorted(set(np.argwhere(~np.isfinite(a))[:, 0].tolist()))
            raise ValueError(f"actions contain NaN or inf (envs {rows})")
        b = self._bufs
        b["actions"][:] = a
        self._broadcast("step")
        done = b["done"].copy()
        infos: dict[str, Any] = {
            "reward_terms": {k: b["terms"][:, j].copy() for j, k in enumerate(REWARD_TERMS)},
            "_reward_terms": np.ones(self.num_envs, dtype=bool),
            "reward_weights": {k: np.full(self.num_envs, v) for k, v in self.reward_weights.items()},
            "_reward_weights": np.ones(self.num_envs, dtype=bool),
            "metrics": {k: b["metrics"][:, j].copy() for j, k in enumerate(METRICS)},
            "_metrics": np.ones(self.num_envs, dtype=bool),
        }
        if done.any():
            infos["final_obs"] = self._obs("final")
            infos["_final_obs"] = done
            infos["episode"] = {
                "r": np.where(done, b["ep_return"], 0.0), "l": np.where(done, b["ep_length"], 0),
                "reward_terms": {k: np.where(done, b["ep_terms"][:, j], 0.0) for j, k in enumerate(REWARD_TERMS)},
                "metrics": {k: np.where(done, b["ep_metrics"][:, j], 0.0) for j, k in enumerate(METRICS)},
            }
            infos["_episode"] = done
        return (self._obs("obs"), b["reward"].copy(), b["terminated"].copy(), b["truncated"].copy(), infos)

    def close_extras(self, **kwargs: Any) -> None:
        if self._batch is not None:
            self._batch.close()
            self._batch = None
        for conn in self._conns:
            try:
                conn.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for p in self._procs:
            p.join(timeout=5)
            if p.is_alive():  # the workers ignore SIGTERM (the parent decides when they stop): SIGKILL
                p.kill()
                p.join(timeout=5)
        for conn in self._conns:
            conn.close()
        self._procs, self._conns = [], []
        if self._shm is not None:
            self._bufs = {}
            self._shm.close()
            self._shm.unlink()
            self._shm = None

    def __del__(self) -> None:
        try:
            if not self.closed:
                self.close()
        except Exception:
            pass


def _close_at_exit(ref) -> None:
    env = ref()
    if env is not None and not env.closed:
        env.close()


def make_vec_env(stage: int, num_envs: int, seed: Optional[int] = None, num_workers: Optional[int] = None,
                 backend: str = "cpu", device: Any = None, njmax: Optional[int] = None,
                 nconmax: Optional[int] = None, **overrides: Any):
    """A vector env of ``num_envs`` stage-``stage`` envs (``overrides`` as in make_env) on one of two backends.

    ``backend="cpu"``: a SmatVecEnv of SmatEnvs in ``num_workers`` processes, NumPy in and out (``device`` is
    ignored). ``backend="warp"``: ``smat.warp_backend.WarpVecEnv``, all worlds stepped by MuJoCo Warp on ``device``
    ('cuda', 'cuda:N' or 'cpu'; None = 'cuda' when available), torch tensors in and out (``num_workers`` is
    ignored); ``njmax`` / ``nconmax`` size its constraint and contact buffers (see smat.warp_backend). Needs
    requirements-gpu.txt.
    """
    if backend == "cpu":
        if njmax is not None or nconmax is not None:
            raise ValueError("njmax / nconmax size MuJoCo Warp's buffers and need backend='warp'")
        return SmatVecEnv(stage_config(stage, **overrides), num_envs, seed=seed, num_workers=num_workers)
    if backend == "warp":
        return _warp_backend().WarpVecEnv(stage_config(stage, **overrides), num_envs, seed=seed, device=device,
                                          njmax=njmax, nconmax=nconmax)
    raise ValueError(f"backend must be 'cpu' or 'warp', got {backend!r}")


def _warp_backend():
    """The ``smat.warp_backend`` module: the one place this module imports it (make_vec_env and
    check_training_args)."""
    import smat.warp_backend  # here, at run time: only the Warp backend needs warp and mujoco_warp (a missing one
    # is reported by smat.warp_backend as one line naming requirements-gpu.txt), and it builds on this module

    return smat.warp_backend


# --------------------------------------------------------------------------------------------------
# The stage scripts' argument check, against the simulation (the rest of the training plumbing is in
# smat.train, re-exported above)
# --------------------------------------------------------------------------------------------------
ENV_OVERRIDE_FIELDS = tuple(f.name for f in dataclasses.fields(StageConfig)
                            if f.type in ("float", "int", float, int) and f.name not in ("stage", "max_episode_steps"))


# The --env settings a preset changes (leg-against-leg contacts, r_qvel's kernel): Stages 2-4 take them from the
# checkpoint they load (inherit_env_settings), so that a loaded human keeps the physics and reward it learned in.
INHERITED_ENV_SETTINGS = tuple(sorted({k for stages in PRESETS.values() for cfg in stages.values()
                                       for k in cfg.get("env", {})}))


def inherit_env_settings(args: Any, ckpt: dict, path: str | os.PathLike, env_flags: dict[str, float]) -> dict:
    """Set ``args.env``'s ``INHERITED_ENV_SETTINGS`` to the values the checkpoint ``ckpt`` (read from ``path``)
    was trained with (its recorded ``--env``, else StageConfig's defaults), over whatever a preset put there.
    ``env_flags``: the --env entries given on the command line (``check_training_args`` returns them); one
    that differs from the checkpoint's is a usage error. Returns the inherited settings."""
    recorded = (ckpt.get("args") or {}).get("env") or {}
    defaults = {f.name: f.default for f in dataclasses.fields(StageConfig)}
    inherited = {}
    for name in INHERITED_ENV_SETTINGS:
        value = float(recorded.get(name, defaults[name]))
        if name in env_flags and float(env_flags[name]) != value:
            usage_error(f"--env {name} {env_flags[name]:g}: {path} was trained with {name} {value:g}; a loaded "
                        f"policy keeps its environment (leave the flag out to use {value:g})")
        inherited[name] = value
    args.env = {**args.env, **inherited}
    return inherited


def check_training_args(args: Any, stage: int, world: int = 1) -> dict[str, int]:
    """Validate a stage script's arguments in one place, before any slow work, and derive the batch sizes.

    Every problem is reported by ``usage_error`` naming the flag. ``num_envs`` / ``num_steps`` left None get
    the backend's defaults (``BATCH_DEFAULTS``: the paper's 65,536-sample batch either way). Returns
    ``batch_size`` (all processes), ``minibatch_size``, ``local_envs``, ``local_minibatch``,
    ``num_iterations`` and ``env_flags`` (the --env entries as given, for ``inherit_env_settings``).
    """
    preset = getattr(args, "preset", "paper")
    check_preset(preset)
    env_flags = dict(getattr(args, "env", {}))  # as given, before the preset's entries merge in
    for name in ("env", "weights", "effort_phase_weights"):  # explicit dict entries merge into the preset's
        if hasattr(args, name):
            setattr(args, name, {**PRESETS[preset][stage].get(name, {}), **getattr(args, name)})
    save = getattr(args, "save", None)
    if (save and os.path.exists(save) and not getattr(args, "resume", False) and not getattr(args, "overwrite", False)
            and int(os.environ.get("RANK", "0")) == 0):
        usage_error(f"--save {save} exists: continue it with --resume, or replace it with --overwrite")
    excitation = getattr(args, "human_excitation", "clip")
    if excitation is not None and excitation not in HUMAN_EXCITATION_MAPS:
        usage_error(f"--human-excitation must be one of {', '.join(HUMAN_EXCITATION_MAPS)}, got {excitation!r}")
    if getattr(args, "lr_schedule", "constant") not in ("constant", "adaptive"):
        usage_error(f"--lr-schedule must be constant or adaptive, got {args.lr_schedule!r}")
    if getattr(args, "lr_schedule", "constant") == "adaptive":
        if getattr(args, "anneal_lr", False):
            usage_error("--anneal-lr and --lr-schedule adaptive both set the learning rate: choose one")
        if not getattr(args, "desired_kl", 0) > 0:
            usage_error(f"--desired-kl must be positive, got {args.desired_kl}")
    # the loss term that is not in the paper, in Stages 1, 2 and 4 (Stage 3 freezes pi_h)
    coef = getattr(args, "human_effort_coef", 0.0)
    if not (math.isfinite(coef) and coef >= 0):
        usage_error(f"--human-effort-coef must be a finite number >= 0 (a negative one rewards effort), got {coef}")
    mean_init = getattr(args, "human_mean_init", None)
    if excitation == "sigmoid" and mean_init is not None and not 0.0 < mean_init < 1.0:
        usage_error(f"--human-mean-init must be in (0, 1) with --human-excitation sigmoid, got {mean_init}")
    lo, hi = getattr(args, "human_log_std_min", None), getattr(args, "human_log_std_max", None)
    if lo is not None and hi is not None and not lo < hi:
        usage_error(f"--human-log-std-min {lo} must be below --human-log-std-max {hi}")
    backend = getattr(args, "backend", "cpu")
    if backend not in BATCH_DEFAULTS:
        usage_error(f"--backend must be cpu or warp, got {backend!r}")
    if backend == "warp":  # its packages are optional (requirements-gpu.txt): say so before any work
        warp_backend = _warp_backend()
        try:
            warp_backend.import_warp()
        except warp_backend.WarpUnavailableError as exc:
            usage_error(f"--backend warp: {exc}")
    for name, default in zip(("num_envs", "num_steps"), BATCH_DEFAULTS[backend]):
        if getattr(args, name, 0) is None:
            setattr(args, name, default)
    positive = ["num_envs", "num_steps", "total_timesteps", "minibatch_size", "update_epochs", "learning_rate",
                "max_episode_steps", "save_every"]
    for name in positive:
        value = getattr(args, name, None)
        if value is not None and not value > 0:
            usage_error(f"--{name.replace('_', '-')} must be positive, got {value}")
    for name in ("gamma", "gae_lambda"):
        value = getattr(args, name)
        if not 0.0 <= value <= 1.0:
            usage_error(f"--{name.replace('_', '-')} must be in [0, 1], got {value}")
    for name in ("clip_coef", "ent_coef", "vf_coef", "max_grad_norm", "obs_clip"):
        value = getattr(args, name)
        if not (value >= 0 and math.isfinite(value)):
            usage_error(f"--{name.replace('_', '-')} must be a finite number >= 0, got {value}")
    if args.target_kl is not None and not args.target_kl > 0:
        usage_error(f"--target-kl must be positive (or None), got {args.target_kl}")
    unknown = sorted(set(args.weights) - set(REWARD_TERMS))
    if unknown:
        usage_error(f"--weights: unknown reward term(s) {', '.join(unknown)}; the terms are {', '.join(REWARD_TERMS)}")
    bad = {k: v for k, v in args.weights.items() if not math.isfinite(v)}
    if bad:
        usage_error(f"--weights: weights must be finite, got {bad}")
    phase = getattr(args, "effort_phase_weights", {})  # the recipe's walk checks, effort phase and pick
    unknown = sorted(set(phase) - set(REWARD_TERMS))
    if unknown:
        usage_error(f"--effort-phase-weights: unknown reward term(s) {', '.join(unknown)}; the terms are "
                    f"{', '.join(REWARD_TERMS)}")
    if not all(math.isfinite(v) for v in phase.values()):
        usage_error(f"--effort-phase-weights: weights must be finite, got {phase}")
    check_every = getattr(args, "walk_check_every", 0)
    if not check_every >= 0:
        usage_error(f"--walk-check-every must be >= 0 (0: off), got {check_every}")
    if not getattr(args, "walk_check_episodes", 1) >= 1:
        usage_error(f"--walk-check-episodes must be >= 1, got {args.walk_check_episodes}")
    phase_coef = getattr(args, "effort_phase_human_effort_coef", None)
    if phase_coef is not None and not (math.isfinite(phase_coef) and phase_coef >= 0):
        usage_error(f"--effort-phase-human-effort-coef must be a finite number >= 0, got {phase_coef}")
    by_step = getattr(args, "effort_phase_by_step", 0)
    if not by_step >= 0:
        usage_error(f"--effort-phase-by-step must be >= 0 (0: the phase begins only once they walk), got {by_step}")
    if by_step and not (phase or phase_coef is not None):
        usage_error("--effort-phase-by-step starts the effort phase: give --effort-phase-weights or "
                    "--effort-phase-human-effort-coef too")
    if (getattr(args, "stop_when_walks", False) or phase or phase_coef is not None) and not check_every:
        usage_error("--stop-when-walks and --effort-phase-* act on the walk checks: give --walk-check-every too")
    if check_every and world > 1:
        usage_error("--walk-check-every: the walk checks run in one training process (not under torchrun)")
    if (phase or phase_coef is not None) and getattr(args, "backend", "cpu") == "warp":
        usage_error("--effort-phase-weights: a reward schedule runs on the CPU backend only (not in "
                    "smat.warp_backend yet)")
    env = getattr(args, "env", {})
    unknown = sorted(set(env) - set(ENV_OVERRIDE_FIELDS))
    if unknown:
        usage_error(f"--env: unknown setting(s) {', '.join(unknown)}; numeric StageConfig fields are "
                    f"{', '.join(ENV_OVERRIDE_FIELDS)}")
    if args.reference is not None and not Path(args.reference).is_file():
        usage_error(f"--reference: no such file {args.reference}")
    settings = dict(env)
    keep_every = getattr(args, "keep_every", 0)
    if not keep_every >= 0:
        usage_error(f"--keep-every must be >= 0 (0: keep no copies), got {keep_every}")
    saturation = getattr(args, "saturation_frac", 0.0)
    if not (math.isfinite(saturation) and 0.0 <= saturation < 1.0):
        usage_error(f"--saturation-frac must be in [0, 1), got {saturation}")
    # Stage 3/4 flags that go straight into StageConfig
    for name in ("tau_max_nm", "exo_reward", "exo_torque_scale"):
        if hasattr(args, name):
            if name in env:  # both would reach the env: one clear line instead of a TypeError at the env's start
                usage_error(f"--env {name}: this stage sets it with its own flag --{name.replace('_', '-')}; "
                            f"give that instead")
            settings[name] = getattr(args, name)
    if getattr(args, "widen_human_obs", True) is False:  # Stage 4 without the human's exo-torque inputs
        settings["human_obs_exo_torque"] = False
    try:  # the environment settings themselves (e.g. tau_max above the motor's peak)
        stage_config(stage, weights=args.weights, **settings)
    except (ValueError, TypeError) as exc:
        flag = ("--exo-torque-scale" if "exo_torque_scale" in str(exc) and hasattr(args, "exo_torque_scale")
                else "--tau-max-nm" if "tau_max" in str(exc) else "--env/--weights")
        usage_error(f"{flag}: {exc}")
    if args.num_envs % world or args.minibatch_size % world:
        usage_error(f"--num-envs {args.num_envs} and --minibatch-size {args.minibatch_size} must divide by the "
                    f"{world} processes")
    batch_size = args.num_envs * args.num_steps
    minibatch_size = min(args.minibatch_size, batch_size)
    if batch_size % minibatch_size:
        usage_error(f"--minibatch-size {args.minibatch_size} must divide the batch {batch_size} "
                    f"(= --num-envs {args.num_envs} x --num-steps {args.num_steps})")
    num_iterations = args.total_timesteps // batch_size
    if num_iterations < 1:
        usage_error(f"--total-timesteps {args.total_timesteps} is less than one PPO batch ({batch_size} = "
                    f"--num-envs {args.num_envs} x --num-steps {args.num_steps})")
    return dict(batch_size=batch_size, minibatch_size=minibatch_size, local_envs=args.num_envs // world,
                local_minibatch=minibatch_size // world, num_iterations=num_iterations, env_flags=env_flags)


# --------------------------------------------------------------------------------------------------
# Does a deterministic policy walk? (smat.walking: the lines and the recipe's rule)
# --------------------------------------------------------------------------------------------------
def walk_episodes(policy: Callable[[dict], np.ndarray], stage: int, env_overrides: Optional[dict] = None, *,
                  episodes: int = 10, seconds: float = 10.0, seed: int = 0, fall_height_m: float = 0.70,
                  strike_bw: float = 0.10) -> dict[str, float]:
    """``episodes`` deterministic episodes of ``policy`` (env observation dict -> env action; a shorter action
    than the env's is padded with zeros: pi_h alone in Stage 2) in the stage-``stage`` env with
    ``env_overrides`` (the run's weights and --env settings), from seeds ``seed`` .. ``seed + episodes - 1``,
    the env's terminations off. A heel strike: a foot's ground force (calcaneus + toes) rises through
    ``strike_bw`` body weights after being below half of it. Returns ``walked`` (episodes lasting ``seconds``
    with >= smat.walking.MIN_STRIKES_PER_LEG strikes per leg), ``episodes``, ``survived_s`` (mean time to a
    fall), ``speed_m_s``, ``activation`` (mean muscle activation), ``rmse_rad``, ``strikes_r`` / ``strikes_l`` (mean
    per episode),
    ``min_strikes`` (fewest of one leg in one episode) and ``alternation`` (share of strikes that alternate)."""
    if episodes < 1 or not seconds > 0:
        raise ValueError(f"walk_episodes: episodes must be >= 1 and seconds > 0, got {episodes}, {seconds}")
    n_steps = int(round(seconds / CONTROL_DT_S))
    overrides = dict(env_overrides or {}, fall_height_m=0.0, max_joint_error_rad=1e9, min_mean_speed_m_s=0.0,
                     max_episode_steps=n_steps + 1)
    env = SmatEnv(stage_config(stage, **overrides))
    action_dim = env.action_space.shape[0]
    touch = {"r": [0, 1], "l": [2, 3]}  # FOOT_TOUCH_SENSORS: r_foot, r_toes, l_foot, l_toes
    foot_force = layout_slices(env.human_obs_layout)["foot_force_bw"]
    survived, walked, speed, act, rmse, strikes, alternation = [], 0, [], [], [], {"r": [], "l": []}, []
    try:
        for ep in range(episodes):
            obs, _ = env.reset(seed=seed + ep)
            down = {side: True for side in touch}  # a start on the ground is not a strike
            sequence, count, t = [], {"r": 0, "l": 0}, 0
            while t < n_steps:
                a = np.zeros(action_dim)
                chosen = np.asarray(policy(obs), dtype=np.float64)
                a[:chosen.size] = chosen
                obs, _, _, _, info = env.step(a)
                t += 1
                if env.data.qpos[2] < fall_height_m:
                    break
                force = obs["human"][foot_force]
                for side, idx in touch.items():
                    f = float(force[idx].sum())
                    if not down[side] and f >= strike_bw:
                        down[side] = True
                        count[side] += 1
                        sequence.append(side)
                    elif down[side] and f < 0.5 * strike_bw:
                        down[side] = False
                speed.append(info["metrics"]["forward_speed_m_s"])
                rmse.append(info["metrics"]["imitation_rmse_rad"])
                act.append(float(env.data.act[:N_MUSCLES].mean()))
            survived.append(t * CONTROL_DT_S)
            for side in touch:
                strikes[side].append(count[side])
            if len(sequence) > 1:
                alternation.append(np.mean([a != b for a, b in zip(sequence, sequence[1:])]))
            walked += int(t >= n_steps and min(count.values()) >= MIN_STRIKES_PER_LEG)
    finally:
        env.close()
    mean = lambda x: float(np.mean(x)) if len(x) else float("nan")  # noqa: E731
    return dict(walked=walked, episodes=episodes, survived_s=mean(survived), speed_m_s=mean(speed),
                activation=mean(act), rmse_rad=mean(rmse), strikes_r=mean(strikes["r"]),
                strikes_l=mean(strikes["l"]), min_strikes=float(min(min(strikes["r"]), min(strikes["l"]))),
                alternation=mean(alternation))


def walk_check(human: Any, human_rms: Any, args: Any, stage: int, env_overrides: dict, pick: dict,
               global_step: int, device: Any = "cpu", *, has_effort_phase: bool = False) -> Optional[str]:
    """One walk check of a training run (stage1_gait.py, stage2_mass.py --walk-check-every): ``walk_episodes`` of
    the deterministic pi_h (``human.mean_net`` on ``human_rms``-normalised inputs, through ``args.human_excitation``)
    on the starts reserved for picking, appended to ``pick["walk_checks"]`` and printed; the rule's decision
    (``smat.walking.walk_check_action``) is recorded in ``pick`` (``picked_at_step`` or ``effort_phase_from_step``
    = ``global_step``) and the record written to the run folder's walk_checks.json. Returns the decision ("pick",
    "effort_phase" or None): the run stops, or switches to its effort phase (the caller's env and loss)."""
    import torch

    def policy(obs):
        with torch.no_grad():
            x = human_rms.normalize(torch.as_tensor(obs["human"][None], dtype=torch.float32, device=device))
            return muscle_excitation(human.mean_net(x)[0], args.human_excitation).cpu().numpy()

    torch.set_num_threads(1)  # a 1-env rollout; idle OpenMP threads would only contend
    check = walk_episodes(policy, stage, env_overrides, episodes=args.walk_check_episodes, seed=args.walk_check_seed)
    pick["walk_checks"].append({"step": global_step, **check})
    print(f"walk check at {global_step:,} steps (starts {args.walk_check_seed}..): {describe_walk(check)}", flush=True)
    action = walk_check_action(pick, check, has_effort_phase=has_effort_phase, stop_when_walks=args.stop_when_walks,
                               step=global_step, effort_phase_by_step=getattr(args, "effort_phase_by_step", 0))
    if action == "pick":
        pick["picked_at_step"] = global_step
    elif action == "effort_phase":
        pick["effort_phase_from_step"] = global_step
    write_walk_checks(os.path.join(args.run_dir, args.run_name), pick)
    return action


def exit_if_picked(pick: dict, save: str, rank: int = 0) -> None:
    """A run whose output the recipe's rule has picked (``pick["picked_at_step"]``) has nothing left to do: say so
    and exit 0, so that --resume of a finished recipe stage leaves it as it is."""
    if pick["picked_at_step"] is not None:
        if rank == 0:
            print(f"{save}: picked at {pick['picked_at_step']:,} steps (the first walk check to meet every walking "
                  f"line); nothing to do", flush=True)
        raise SystemExit(0)
