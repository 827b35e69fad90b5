"""Training plumbing shared by the four stage scripts: checkpoints, argument checks, presets, stop requests, run logs.

The stage scripts import only ``smat_env``, which re-exports every name here; this module is their home, so
that what reads or writes a run's files needs no simulator (it imports neither ``smat_env`` nor MuJoCo nor
gymnasium; ``smat.nets`` reads a checkpoint's networks through it):

* versioned, atomic checkpoints (``save_checkpoint`` / ``load_checkpoint``, errors as ``CheckpointError``,
  ``load_weights``) and what ``--resume`` must match (``check_resume_args``, ``human_excitation_of``);
* the presets (``PRESETS``, ``preset_args``, ``preset_summary``), the batch defaults per backend
  (``BATCH_DEFAULTS``) and the one-line usage error (``usage_error``); ``smat_env.check_training_args``
  checks the arguments against the simulation with them;
* the training device (``resolve_device``), Ctrl-C / SIGTERM handling (``StopRequest``), per-iteration episode
  statistics (``EpisodeLog``) and the run log (``RunLogger``: TensorBoard, progress.csv, learning_curve.png).

torch and tensorboard are imported inside the functions that use them: ``import smat_env`` (which imports
this module) stays free of torch, and so do the vector env's worker processes, which import smat_env.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any, NoReturn, Optional

import numpy as np

from exo_device.contract import CONTROL_DT_S, atomic_write
from smat.spec import METRICS, REWARD_TERMS

# --------------------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------------------
CHECKPOINT_VERSION = 1
CHECKPOINT_KEYS = ("version", "stage", "human", "exo", "critic", "normalizer", "args", "global_step", "optimizer")
# Written by the stage scripts, not required of a checkpoint (older ones lack them): "rng", the torch RNG state,
# so that --resume samples actions and minibatches where the run left off; "loaded_from", the checkpoint the run
# started from (``loaded_from`` below); "pick", the recipe's walk checks and picked step (Stages 1-2, smat.walking).
CHECKPOINT_OPTIONAL_KEYS = ("rng", "loaded_from", "pick")
STAGE_SCRIPTS = {1: "stage1_gait.py", 2: "stage2_mass.py", 3: "stage3_exo.py", 4: "stage4_coadapt.py"}


class CheckpointError(ValueError):
    """A checkpoint that is missing, unreadable, of another stage or version, or whose shapes do not fit."""


@contextlib.contextmanager
def exit_on_checkpoint_error():
    """In the stage scripts: report a CheckpointError as one line on stderr and exit with status 2."""
    try:
        yield
    except CheckpointError as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None


def save_checkpoint(path: str | os.PathLike, ckpt: dict) -> None:
    """Atomically save a stage checkpoint (a dict of tensors and plain values with ``CHECKPOINT_KEYS``)."""
    import torch

    missing = [k for k in CHECKPOINT_KEYS if k not in ckpt]
    if missing:
        raise ValueError(f"checkpoint lacks keys {missing}")

    def to_cpu(x):  # a GPU run's checkpoint loads on any CPU-only machine
        if isinstance(x, torch.Tensor):
            return x.detach().cpu()
        if isinstance(x, dict):
            return {k: to_cpu(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return type(x)(to_cpu(v) for v in x)
        return x

    ckpt = to_cpu(ckpt)
    atomic_write(path, lambda f: torch.save(ckpt, f))


def load_checkpoint(path: str | os.PathLike, expected_stage: int | tuple[int, ...]) -> dict:
    """Load a stage checkpoint with ``weights_only=True`` and check it is what the caller expects.

    Raises CheckpointError naming the problem for a missing or corrupted file, a
    file that is not a SMAT checkpoint, another version, or a checkpoint of the wrong stage.
    """
    import torch

    p = Path(path)
    expected = (expected_stage,) if isinstance(expected_stage, int) else tuple(expected_stage)
    want = " or ".join(f"Stage {s} ({STAGE_SCRIPTS[s]} -> stage{s}.pt)" for s in expected)
    if not p.exists():
        raise CheckpointError(f"checkpoint not found: {p} (expected a {want} checkpoint)")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:
        first = (str(exc).splitlines() or [""])[0]
        detail = first if len(first) <= 160 else first[:160].rsplit(" ", 1)[0] + " ..."
        raise CheckpointError(f"{p}: cannot read the checkpoint: the file is truncated, corrupted or not a torch "
                              f"checkpoint ({type(exc).__name__}: {detail})") from exc
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{p}: not a SMAT checkpoint (a {type(ckpt).__name__}, expected a dict)")
    missing = [k for k in CHECKPOINT_KEYS if k not in ckpt]
    if missing:
        raise CheckpointError(f"{p}: not a SMAT checkpoint, missing keys {missing}")
    if ckpt["version"] != CHECKPOINT_VERSION:
        raise CheckpointError(f"{p}: checkpoint version {ckpt['version']}, "
                              f"this code reads version {CHECKPOINT_VERSION}")
    if ckpt["stage"] not in expected:
        raise CheckpointError(f"{p}: this is a Stage {ckpt['stage']} checkpoint; expected a {want} checkpoint")
    return ckpt


def loaded_from(ckpt: dict, path: Optional[str | os.PathLike], resuming: bool) -> Optional[dict]:
    """The checkpoint a run started from, as every checkpoint of the run records it: {"path", "stage",
    "global_step"} of ``ckpt``, the one given to --load at ``path`` (a fresh Stage 1 records None). --resume
    keeps what the resumed checkpoint ``ckpt`` records (None for one written before this record existed), so a
    run continued many times still names its source and the source's step."""
    if resuming:
        return ckpt.get("loaded_from")
    return {"path": str(path), "stage": int(ckpt["stage"]), "global_step": int(ckpt["global_step"])}


def human_excitation_of(ckpt: dict, requested: Optional[str], path: str | os.PathLike) -> str:
    """The action-to-excitation map pi_h was trained with (``muscle_excitation``), as the checkpoint records it
    (checkpoints from before the switch: "clip"). An explicit ``--human-excitation`` that differs is a usage
    error: the loaded pi_h would drive the muscles through a map it never learned."""
    recorded = (ckpt.get("args") or {}).get("human_excitation") or "clip"
    if requested is not None and requested != recorded:
        usage_error(f"--human-excitation {requested}: {path} holds a pi_h trained with --human-excitation "
                    f"{recorded}; leave the flag out to use that")
    return recorded


def exo_is_symmetric(exo_state: Optional[dict]) -> bool:
    """Whether a saved pi_e is the symmetric one (``exo_symmetric_forward``: one output per forward, run for
    each leg), read from its weights: its output layer has one row instead of two."""
    out = (exo_state or {}).get("mean_net.4.weight")
    return out is not None and tuple(out.shape)[:1] == (1,)


def exo_symmetric_of(ckpt: dict, requested: Optional[bool], path: str | os.PathLike) -> bool:
    """Stage 4's ``--exo-symmetric-forward``: as the loaded pi_e is built (a checkpoint without one, Stage 2:
    the flag, default off). An explicit value that differs from the loaded pi_e is a usage error."""
    if ckpt.get("exo") is None:
        return bool(requested)
    loaded = exo_is_symmetric(ckpt["exo"])
    if requested is not None and requested != loaded:
        usage_error(f"--exo-symmetric-forward {requested}: {path} holds a pi_e built "
                    f"{'with' if loaded else 'without'} it; leave the flag out to use that")
    return loaded


# The settings that define a run, with the value a checkpoint from before the setting existed was trained with
# (None: every checkpoint records it), except in RESUME_NONE_IS_A_SETTING.
RESUME_MUST_MATCH = {"preset": "paper", "human_excitation": "clip", "lr_schedule": "constant", "num_envs": None,
                     "num_steps": None, "env": None, "weights": None, "human_effort_coef": 0.0,
                     "exo_torque_scale": 1.0, "exo_symmetric_forward": False,
                     "walk_check_every": 0, "walk_check_seed": 500, "walk_check_episodes": 10,
                     "stop_when_walks": False, "effort_phase_weights": {}, "effort_phase_human_effort_coef": None,
                     "effort_phase_by_step": 0}
# Settings whose None is itself a setting (the paper's), not "not given here": compared None included, and an older
# checkpoint without them was trained with None.
RESUME_NONE_IS_A_SETTING = {"effort_phase_human_effort_coef"}

# Flags whose experiments lost and that left the stage scripts (docs/notebook/removed_flags.md), each with its
# "off" value: a checkpoint that records another value was trained with the flag, by the code of commit
# REMOVED_FLAGS_LAST_COMMIT (git show 261b84b:stage4_coadapt.py), the last that has them. --resume refuses such a
# run (this code would go on without the flag). An evaluation reads it: each acted in training only, except
# Stage 4's human_obs_applied_torque, which changed what pi_h's two exo-torque inputs hold (smat.rollouts refuses it).
REMOVED_FLAGS_LAST_COMMIT = "261b84b"
REMOVED_FLAGS = {"assist_start": 0.0, "pose_error_start": None, "exo_bound_coef": 0.0, "tau_max_start": None,
                 "exo_learning_rate": None, "human_obs_applied_torque": False}


def removed_flags_of(ckpt: dict) -> dict[str, Any]:
    """The removed flags (``REMOVED_FLAGS``) that the checkpoint ``ckpt`` was trained with, and their values."""
    recorded = ckpt.get("args") or {}
    return {k: recorded[k] for k, off in REMOVED_FLAGS.items() if recorded.get(k, off) != off}


def describe_removed_flags(used: dict[str, Any]) -> str:
    """``--tau-max-start 6.0, --human-obs-applied-torque True``, and where the code that trained them lives."""
    flags = ", ".join(f"--{k.replace('_', '-')} {v}" for k, v in used.items())
    return (f"{flags}, removed from the stage scripts after commit {REMOVED_FLAGS_LAST_COMMIT} "
            f"(docs/notebook/removed_flags.md; that code: git worktree add ../smat-{REMOVED_FLAGS_LAST_COMMIT} "
            f"{REMOVED_FLAGS_LAST_COMMIT})")


def is_picked(ckpt: dict) -> bool:
    """Whether the recipe's rule picked this checkpoint's run (its ``pick`` record names a step; smat.walking)."""
    return (ckpt.get("pick") or {}).get("picked_at_step") is not None


def check_resume_args(args: Any, ckpt: dict, path: str | os.PathLike) -> None:
    """--resume continues the run in the checkpoint: a setting that defines it (``RESUME_MUST_MATCH``) given
    differently now is a CheckpointError naming both values, and so is a run trained with a removed flag
    (``REMOVED_FLAGS``), which this code cannot continue, and so is a copy without optimizer state
    (``smat.recipe slim``) with steps left to train: neither picked by its recipe rule nor at --total-timesteps."""
    recorded = ckpt.get("args") or {}
    used = removed_flags_of(ckpt)
    if used:
        raise CheckpointError(f"{path} was trained with {describe_removed_flags(used)}: resume it with that code")
    for name, old_default in RESUME_MUST_MATCH.items():
        none_is_a_setting = name in RESUME_NONE_IS_A_SETTING
        if not hasattr(args, name) or (name not in recorded and old_default is None and not none_is_a_setting):
            continue
        value, now = recorded.get(name, old_default), getattr(args, name)
        if (now is not None or none_is_a_setting) and value != now:
            raise CheckpointError(f"{path} was trained with --{name.replace('_', '-')} {value}; this run "
                                  f"has {now}: give the same to --resume it")
    if "optimizer" in ckpt and ckpt["optimizer"] is None:
        # let through where there is nothing left to train, so the script never needs the state: a picked
        # Stage 1-2 exits at its pick, a run at its --total-timesteps runs no iteration
        total, step = int(getattr(args, "total_timesteps", 0) or 0), int(ckpt.get("global_step", 0))
        if not (is_picked(ckpt) or 0 < total <= step):
            raise CheckpointError(f"{path} holds no optimizer state (a finished run's copy kept small by `python -m "
                                  f"smat.recipe slim`) and this run has steps left ({step:,} of {total:,}): it "
                                  f"cannot be resumed; --load it to start a new run")


def load_weights(module, state_dict: dict, what: str, path: str | os.PathLike) -> None:
    """``module.load_state_dict(state_dict)`` with an error that names the expected and found shapes."""
    expected = {k: tuple(v.shape) for k, v in module.state_dict().items()}
    found = {k: tuple(v.shape) for k, v in state_dict.items()}
    if expected != found:
        diff = {k: (expected.get(k), found.get(k)) for k in sorted(set(expected) | set(found))
                if expected.get(k) != found.get(k)}
        detail = "; ".join(f"{k}: expected {e}, found {f}" for k, (e, f) in list(diff.items())[:4])
        raise CheckpointError(f"{path}: the {what} weights do not fit this network ({detail})")
    module.load_state_dict(state_dict)


def episode_statistics(episodes: list[tuple[float, int, dict[str, float], dict[str, float]]]) -> dict[str, float]:
    """Means over the episodes finished in one iteration: return, length (control steps and seconds), every
    reward term's per-episode sum (unweighted) and every ``METRICS`` per-episode mean. Each episode is
    ``(return, length, reward_terms, metrics)``. NaN when no episode finished, so the columns stay the same."""
    out = {"charts/episodes": float(len(episodes))}
    mean = lambda xs: float(np.mean(xs)) if episodes else float("nan")  # noqa: E731
    out["charts/episodic_return"] = mean([e[0] for e in episodes])
    out["charts/episodic_length"] = mean([e[1] for e in episodes])
    out["charts/episodic_length_s"] = out["charts/episodic_length"] * CONTROL_DT_S
    for k in REWARD_TERMS:
        out[f"episode/{k}"] = mean([e[2][k] for e in episodes])
    for k in METRICS:
        out[f"episode/{k}"] = mean([e[3][k] for e in episodes])
    return out


class EpisodeLog:
    """Collects the episodes that finish during one PPO iteration from the vector env's ``infos``.

    ``add(infos)`` is called after every step; it only keeps references (NumPy arrays from the CPU env, torch
    tensors on the GPU from the Warp env), so nothing is copied to the host per step. ``pop_statistics()``
    at the end of the iteration moves them to the host once and returns ``episode_statistics``.
    """

    def __init__(self) -> None:
        self._steps: list[tuple[Any, Any, Any, dict, dict]] = []

    def add(self, infos: dict) -> None:
        if "episode" in infos:
            e = infos["episode"]
            self._steps.append((infos["_episode"], e["r"], e["l"], e["reward_terms"], e["metrics"]))

    def pop_statistics(self) -> dict[str, float]:
        host = lambda x: x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)  # noqa: E731
        episodes = []
        for mask, r, ln, terms, metrics in self._steps:
            idx = np.flatnonzero(host(mask))
            if idx.size == 0:
                continue
            r, ln = host(r)[idx], host(ln)[idx]
            terms = {k: host(v)[idx] for k, v in terms.items()}
            metrics = {k: host(v)[idx] for k, v in metrics.items()}
            for j in range(idx.size):
                episodes.append((float(r[j]), int(ln[j]), {k: float(v[j]) for k, v in terms.items()},
                                 {k: float(v[j]) for k, v in metrics.items()}))
        self._steps = []
        return episode_statistics(episodes)


class StopRequest:
    """Ctrl-C (SIGINT) and SIGTERM as a request to stop at the next safe point, not an exception.

    The stage scripts poll ``requested`` between environment steps and after each PPO update, drop a
    half-collected rollout, save the checkpoint of the last finished iteration and exit with
    ``exit_code`` (130 for SIGINT, 143 for SIGTERM). A second signal stops at once (SystemExit with the
    same code, no traceback; the vector env's workers are still closed at exit).
    """

    # ``timeout -s INT`` signals the process and then its whole group, and torchrun's agent follows a
    # terminal's Ctrl-C with SIGTERM: one request can arrive twice within milliseconds. A second signal
    # this soon counts once.
    REPEAT_WINDOW_S = 0.5

    def __init__(self) -> None:
        self.signum: Optional[int] = None
        self._first_at = -math.inf
        self.resume_hint = ""  # set by the stage script once a loadable checkpoint exists
        self._previous = {sig: signal.signal(sig, self._handle) for sig in (signal.SIGINT, signal.SIGTERM)}

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:
            if time.monotonic() - self._first_at < self.REPEAT_WINDOW_S:
                return  # the same request delivered to the process group as well (or SIGTERM after SIGINT
                # from torchrun's agent)
            print(f"{signal_name(signum)} again: stopping now, without saving the current iteration"
                  + (f"; {self.resume_hint}" if self.resume_hint else ""), file=sys.stderr, flush=True)
            raise SystemExit(128 + signum)
        self.signum, self._first_at = signum, time.monotonic()
        print(f"{signal_name(signum)}: stopping after the current step (again to stop at once)", flush=True)

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def requested_by_any(self, world: int, device=None) -> bool:
        """Whether any process asked to stop. Under torchrun (``world`` > 1) every process calls this at the
        same point of each iteration and they agree (one tiny all_reduce), so none waits in a collective
        for a process that has left; a process that got no signal of its own then exits with 143."""
        if world == 1:
            return self.requested
        import torch  # only under torchrun, where torch is loaded already
        import torch.distributed as dist

        flag = torch.tensor([1.0 if self.requested else 0.0], device=device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        if flag.item() > 0 and self.signum is None:
            self.signum = int(signal.SIGTERM)
        return self.signum is not None

    @property
    def name(self) -> str:
        return signal_name(self.signum) if self.signum else ""

    @property
    def exit_code(self) -> int:
        return 128 + (self.signum or 0)

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def signal_name(signum: int) -> str:
    return signal.Signals(signum).name


def print_doc_on_help(doc: str, argv: list[str]) -> None:
    """With ``-h`` / ``--help`` in ``argv``, print a stage script's docstring as it is written, line by line. The
    scripts then give tyro an empty description, so that its usage line and options follow: tyro joins a
    description's lines (it keeps a line break only before a line that does not start with a letter), which ran
    "-> stage1.pt" and "Reward terms ..." into one line."""
    if "-h" in argv or "--help" in argv:
        if hasattr(signal, "SIGPIPE"):  # `--help | head` ends quietly, as a Unix tool does, not with a traceback
            signal.signal(signal.SIGPIPE, signal.SIG_DFL)
        print(doc.strip() + "\n", flush=True)


def usage_error(message: str) -> NoReturn:
    """A bad command-line value: one line ``error: ...`` on stderr, exit status 2 (like tyro's own errors)."""
    print(f"error: {message}", file=sys.stderr, flush=True)
    raise SystemExit(2)


# (num_envs, num_steps) per backend: Table II's 32 x 2048 on the CPU; on a GPU the same 65,536 samples per
# iteration as 4096 worlds x 16 steps (a shorter GAE horizon, bootstrapped from V at the rollout's end).
BATCH_DEFAULTS = {"cpu": (32, 2048), "warp": (4096, 16)}

# Named settings of the stage scripts' Args (``--preset``). "paper" is every script's own defaults (Tables I
# and II). "fast" bundles the choices measured side by side to learn more per sample on a CPU (README, "The
# fast preset"): small rollouts with many small PPO steps (an adaptive learning rate, at its 1e-5 floor in
# the measured runs), squashed excitations with a bounded std, effort that costs something (in the reward and,
# --human-effort-coef, on pi_h's mean excitations in the loss), a wider r_qvel kernel and no leg-against-leg
# contacts. A preset sets the fields a script has; explicit flags override its
# values; ``--env`` / ``--weights`` entries merge into the preset's (key by key).
_FAST_PPO = dict(num_steps=32, minibatch_size=256, update_epochs=5, clip_coef=0.2, target_kl=None,
                 lr_schedule="adaptive", desired_kl=0.01, learning_rate=3e-4)
_FAST_ENV = dict(qvel_kernel=1.0, leg_self_collision=0)
_FAST_HUMAN_STD = dict(human_log_std_min=math.log(0.05), human_log_std_max=0.0)
# The recipe ends an episode when an imitated angle is 0.6 rad off the reference (the env's default: 1.0): at
# 1.0, seed 2 settled into a gait with the hips ~15 deg extended from the reference (imitation RMSE 0.30 rad at
# 5.8 M steps, 1.7 s to a fall); at 0.6 it was at 0.21 rad after 1 M (docs/notebook/2026-12-25_recipe_seed2.md).
_RECIPE_ENV = dict(_FAST_ENV, max_joint_error_rad=0.6)
# Stage 1's budget; its effort phase begins at the latest at half of it, walking or not: seed 2 first walked at
# 8.1 M steps with 0.42 activation and lowered it by ~0.04 per M in the phase, too slowly to meet 0.25 by 11.3 M
# (docs/notebook/2026-12-25_recipe_seed2.md); the shipped seed and seed 3 needed 3-4.5 M steps in the phase.
_RECIPE_STAGE1_STEPS = 11_272_192
# Stage 1 at a constant rate 1e-4, not the fast preset's adaptive one: that rule acts on each minibatch's KL and so
# climbs at every update's start and falls back by its end (its logged value sat at the 1e-5 floor while approx_kl
# stayed at 0.04); a constant 1e-4 kept seed 2 on its feet 4.15 s at 2.36 M steps against the adaptive run's
# 1.80 s, from zero on one core each (docs/notebook/2026-12-25_recipe_seed2.md). The fourth recipe; Stage 2 keeps
# the shipped run's rate.
_RECIPE_STAGE1_LR = dict(lr_schedule="constant", learning_rate=1e-4)
PRESETS: dict[str, dict[int, dict[str, Any]]] = {
    "paper": {1: {}, 2: {}, 3: {}, 4: {}},
    "fast": {
        1: dict(_FAST_PPO, **_FAST_HUMAN_STD, human_excitation="sigmoid", human_log_std_init=-1.4,
                human_effort_coef=0.2, env=dict(_FAST_ENV), weights=dict(r_muscle=0.5)),
        2: dict(_FAST_PPO, **_FAST_HUMAN_STD, learning_rate=2e-4, human_effort_coef=0.2, env=dict(_FAST_ENV),
                weights=dict(r_muscle=0.5)),
        3: dict(_FAST_PPO, learning_rate=2e-4, env=dict(_FAST_ENV)),
        4: dict(_FAST_PPO, **_FAST_HUMAN_STD, learning_rate=2e-4, human_effort_coef=0.2, env=dict(_FAST_ENV)),
    },
    # From zero to the verdict with one setting (docs/recipe.md; `SEED=n bash run_smat.sh recipe`): what the shipped
    # seed-1 chain needed, carried from step 0. Stage 1: the fast PPO without the effort penalty until the walk
    # checks (every 256 iterations = 262,144 steps, on the starts reserved for picking) first see >= 90 % walk
    # (or at half the budget, walking or not), then Stage 2's weights and the effort penalty; the stage ends at
    # the first check that meets every walking line. Stage 2 the same from its start, with the rate the shipped
    # run used. Stages 1-2 end an episode at 0.6 rad of imitation error (_RECIPE_ENV; Stages 3-4 inherit it with the
    # rest of the human's env). Stages 3-4: Tables I-II, in the loaded human's physics, Stage 4 at the shipped
    # seed's length.
    "recipe": {
        1: dict(_FAST_PPO, **_FAST_HUMAN_STD, **_RECIPE_STAGE1_LR, human_excitation="sigmoid",
                human_log_std_init=-1.4, env=dict(_RECIPE_ENV), weights=dict(r_muscle=0.5),
                total_timesteps=_RECIPE_STAGE1_STEPS,
                walk_check_every=256, stop_when_walks=True, effort_phase_weights=dict(r_muscle=2.0, r_fwd=1.5),
                effort_phase_human_effort_coef=0.2, effort_phase_by_step=_RECIPE_STAGE1_STEPS // 2),
        2: dict(_FAST_PPO, **_FAST_HUMAN_STD, learning_rate=1e-5, human_effort_coef=0.2, env=dict(_RECIPE_ENV),
                weights=dict(r_muscle=2.0, r_fwd=1.5), total_timesteps=1_572_864, walk_check_every=256,
                stop_when_walks=True),
        3: dict(total_timesteps=1_114_112, keep_every=0),
        4: dict(total_timesteps=917_504, keep_every=0),
    },
}


# KEY VALUE ... flags: a second occurrence would replace the first in tyro
DICT_FLAGS = ("--env", "--weights", "--effort-phase-weights")


def merge_dict_flags(argv: list[str]) -> list[str]:
    """``argv`` with repeated ``--env`` / ``--weights`` flags merged into their first occurrence
    (``--env a 1 --env b 2`` -> ``--env a 1 b 2``), since tyro keeps only the last; the same key given twice
    with different values is a usage error naming it."""
    out: list[str] = []
    pairs: dict[str, list[str]] = {}  # flag -> its KEY VALUE tokens, all occurrences together
    i = 0
    while i < len(argv):
        arg = argv[i]
        i += 1
        if arg not in DICT_FLAGS:
            out.append(arg)
            continue
        j = i
        while j < len(argv) and not argv[j].startswith("--"):
            j += 1
        given = dict(zip(pairs.get(arg, [])[0::2], pairs.get(arg, [])[1::2]))
        for key, value in zip(argv[i:j:2], argv[i + 1:j:2]):
            if key in given and not _same_value(given[key], value):
                usage_error(f"{arg} {key} is given twice, as {given[key]} and {value}: give it once")
            given[key] = value
        if arg not in pairs:
            out.append(arg)  # the flag stays where it first came; its pairs are filled in below
        pairs.setdefault(arg, []).extend(argv[i:j])
        i = j
    return [t for arg in out for t in ([arg, *pairs[arg]] if arg in pairs else [arg])]


def _same_value(a: str, b: str) -> bool:
    """Two command-line values equal as numbers (1 and 1.0) or, failing that, as text."""
    try:
        return float(a) == float(b)
    except ValueError:
        return a == b


def preset_args(args_class: type, stage: int, argv: list[str]):
    """The default ``args_class()`` of a stage script with the preset named by ``--preset`` in ``argv``
    applied (the paper's when none is given): tyro then parses the flags over these defaults, so explicit
    flags win. An unknown preset is one ``error:`` line listing the presets."""
    name = "paper"
    for i, arg in enumerate(argv):
        if arg == "--preset" and i + 1 < len(argv):
            name = argv[i + 1]
        elif arg.startswith("--preset="):
            name = arg.split("=", 1)[1]
    check_preset(name)
    fields = {f.name for f in dataclasses.fields(args_class)}
    # --env / --weights stay empty here (a non-empty dict default would make tyro take fixed keys instead of
    # KEY VALUE pairs): check_training_args merges the preset's entries under the flags' own
    values = {k: v for k, v in PRESETS[name][stage].items() if k in fields and not isinstance(v, dict)}
    return dataclasses.replace(args_class(), preset=name, **values)


def check_preset(name: str) -> None:
    if name not in PRESETS:
        usage_error(f"--preset: unknown preset {name!r}; the presets are {', '.join(PRESETS)}")


def preset_summary(args: Any, args_class: type) -> str:
    """``preset <name>`` and every resolved value that differs from the script's (paper) defaults."""
    paper = dataclasses.asdict(args_class())
    diff = [f"{k}={v}" for k, v in dataclasses.asdict(args).items()
            if k not in ("preset", "save", "load", "run_dir", "run_name", "resume", "overwrite") and v != paper.get(k)]
    return f"preset {args.preset}" + (f" ({', '.join(diff)})" if diff else "")


def resolve_device(backend: str, device: Optional[str], local_rank: int = 0) -> str:
    """The torch device of a training run: ``device`` if given, else ``cuda`` for the Warp backend when a GPU
    exists, else ``cpu``; under torchrun a bare ``cuda`` means this process's GPU, ``cuda:LOCAL_RANK``.
    An unusable device is a usage error."""
    import torch

    if device is None:
        device = "cuda" if backend == "warp" and torch.cuda.is_available() else "cpu"
    if device == "cuda" and "LOCAL_RANK" in os.environ:
        device = f"cuda:{local_rank}"
    try:
        dev = torch.device(device)
    except RuntimeError as exc:
        usage_error(f"--device {device!r}: {exc}")
    if dev.type == "cuda" and not torch.cuda.is_available():
        usage_error(f"--device {device}: this machine has no CUDA GPU (torch {torch.__version__}); use --device cpu")
    if backend == "cpu" and dev.type != "cpu":
        print(f"note: --backend cpu steps the environment on the CPU; the learner runs on {device}", flush=True)
    return str(dev)


# --------------------------------------------------------------------------------------------------
# Exo saturation and the authors' checkpoint rule (Stages 3-4)
# --------------------------------------------------------------------------------------------------
# The authors' README (SMAT-Exo): "the exo torque saturates if training runs too long; use the last checkpoint
# before it saturates". A command counts as saturated at |u| >= SATURATED_U; a checkpoint counts as saturated
# when more than --saturation-frac of its deterministic commands on its last rollout's states are.
SATURATED_U = 0.95
CYCLE_BINS = 20  # phase bins of the training-time cycle profile (5 % each)


def exo_saturation(u_mean: Any, phase_sin_cos: Any) -> dict[str, float]:
    """The exo's saturation and its cycle peaks on one rollout: ``u_mean`` (..., 2) pi_e's deterministic commands
    [u_r, u_l] (clipped to [-1, 1] here), ``phase_sin_cos`` (..., 2) the env's gait-phase clock of the same steps
    (the human observation's ``phase_sin_cos``; 0 = the reference's right heel strike). Returns
    ``exo/saturated_frac`` (the fraction of |u| >= SATURATED_U) and ``exo/cycle_flexion_peak`` /
    ``exo/cycle_extension_peak`` (the largest and smallest phase-binned mean u, both legs, the left leg's
    phase shifted by half a cycle) with their ``_pct`` (% of the cycle, bin centre). Torch tensors or arrays."""
    u = np.clip(np.asarray(u_mean, dtype=np.float64).reshape(-1, 2), -1.0, 1.0)
    sc = np.asarray(phase_sin_cos, dtype=np.float64).reshape(-1, 2)
    phase = (np.arctan2(sc[:, 0], sc[:, 1]) / (2 * math.pi)) % 1.0
    phases = np.concatenate([phase, (phase + 0.5) % 1.0])
    bins = np.minimum((phases * CYCLE_BINS).astype(int), CYCLE_BINS - 1)
    values = np.concatenate([u[:, 0], u[:, 1]])
    counts = np.bincount(bins, minlength=CYCLE_BINS)
    profile = np.bincount(bins, weights=values, minlength=CYCLE_BINS) / np.maximum(counts, 1)
    profile[counts == 0] = np.nan
    hi, lo = int(np.nanargmax(profile)), int(np.nanargmin(profile))
    centre = lambda k: 100.0 * (k + 0.5) / CYCLE_BINS  # noqa: E731
    return {"exo/saturated_frac": float(np.mean(np.abs(u) >= SATURATED_U)),
            "exo/cycle_flexion_peak": float(profile[hi]), "exo/cycle_flexion_peak_pct": centre(hi),
            "exo/cycle_extension_peak": float(profile[lo]), "exo/cycle_extension_peak_pct": centre(lo)}


def keep_checkpoint(save: str | os.PathLike, global_step: int, saturated_frac: float, threshold: float) -> dict:
    """Keep a copy of the checkpoint just written at ``save`` as ``<stem>_<global_step>.pt`` beside it and record
    it in ``<stem>_kept.json``: every kept copy with its step and ``exo/saturated_frac``, the ``threshold``, and
    ``last_unsaturated``, the last kept copy before the first saturated one (saturated_frac > threshold), as the
    authors' rule picks it (None while the first kept copy is already saturated). A resumed run drops the
    entries past its step. Both files are written atomically. Returns the index."""
    save = Path(save)
    copy = save.with_name(f"{save.stem}_{global_step}{save.suffix}")
    data = save.read_bytes()
    atomic_write(copy, lambda f: f.write(data))
    index_path = save.with_name(f"{save.stem}_kept.json")
    kept = json.loads(index_path.read_text())["kept"] if index_path.exists() else []
    kept = [k for k in kept if k["global_step"] < global_step]
    kept.append({"path": copy.name, "global_step": int(global_step), "saturated_frac": float(saturated_frac)})
    last = None
    for k in kept:
        if k["saturated_frac"] > threshold:
            break
        last = k["path"]
    index = {"threshold": float(threshold), "saturated_u": SATURATED_U, "last_unsaturated": last, "kept": kept}
    atomic_write(index_path, lambda f: f.write(json.dumps(index, indent=1) + "\n"), mode="w")
    return index


class RunLogger:
    """TensorBoard event files, ``progress.csv`` (one row per PPO iteration, flushed and fsynced) and a
    learning-curve PNG (``learning_curve.png``, redrawn every ``plot_every_s`` -- or 50x the last drawing's time
    if that is longer, so drawing never takes more than ~2 % of a run -- and at close; not with ``draw_curve=False``)
    in ``run_dir``,
    and a one-line progress report per iteration on stdout (``iter i/N``, elapsed, ETA, episode seconds)."""

    def __init__(self, run_dir: str | os.PathLike, hyperparameters: dict, num_iterations: int = 0,
                 start_iteration: int = 1, plot_every_s: float = 120.0, continue_at_step: Optional[int] = None,
                 draw_curve: bool = True) -> None:
        from torch.utils.tensorboard import SummaryWriter  # tensorboard and torch: only a training run needs them

        self.dir = Path(run_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.writer = SummaryWriter(str(self.dir))
        table = "\n".join(f"|{k}|{v}|" for k, v in hyperparameters.items())
        self.writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + table)
        self.csv_path = self.dir / "progress.csv"
        self.png_path = self.dir / "learning_curve.png"
        self._columns: Optional[list[str]] = None
        if continue_at_step is not None and self.csv_path.exists():
            self._continue_csv(continue_at_step)
        else:
            self._csv = open(self.csv_path, "w", buffering=1)
        self.num_iterations, self.start_iteration = num_iterations, start_iteration
        self._t0 = time.time()
        self._last_plot = self._t0
        self.plot_every_s = plot_every_s
        self.draw_curve = draw_curve  # False (--no-learning-curve): progress.csv and TensorBoard only
        self._plot_cost_s = 0.0
        self._title = str(hyperparameters.get("exp_name", ""))

    def _continue_csv(self, step: int) -> None:
        """A resumed run continues the same progress.csv: the rows up to the checkpoint's ``step`` are kept
        (rows written after it, by iterations the checkpoint does not hold, are dropped), then appended to."""
        lines = self.csv_path.read_text().splitlines()
        step_of = lambda ln: ln.split(",", 1)[0]  # noqa: E731
        kept = lines[:1] + [ln for ln in lines[1:] if step_of(ln).isdigit() and int(step_of(ln)) <= step]
        atomic_write(self.csv_path, lambda f: f.write("\n".join(kept) + "\n"), mode="w")
        self._columns = lines[0].split(",")[2:] if lines else None
        self._csv = open(self.csv_path, "a", buffering=1)

    def log(self, global_step: int, iteration: int, stats: dict[str, float]) -> None:
        for k, v in stats.items():
            self.writer.add_scalar(k, v, global_step)
        self.writer.flush()
        if self._columns is None:
            self._columns = list(stats)
            self._csv.write(",".join(["global_step", "iteration"] + self._columns) + "\n")
        row = [str(global_step), str(iteration)] + [f"{stats.get(k, float('nan')):.6g}" for k in self._columns]
        self._csv.write(",".join(row) + "\n")
        self._csv.flush()
        os.fsync(self._csv.fileno())
        g = lambda k: stats.get(k, float("nan"))  # noqa: E731
        elapsed = time.time() - self._t0
        done = iteration - self.start_iteration + 1
        eta = elapsed / done * (self.num_iterations - iteration) if done > 0 else float("nan")
        total = f"/{self.num_iterations}" if self.num_iterations else ""
        print(f"iter {iteration}{total} | step {global_step:,d} | {_clock(elapsed)} elapsed, ETA {_clock(eta)} | "
              f"SPS {g('charts/SPS'):.0f} | training episodes (sampled, terminations on) {g('charts/episodes'):.0f}: "
              f"{g('charts/episodic_length_s'):.2f} s, return {g('charts/episodic_return'):.3f}, "
              f"{g('episode/forward_speed_m_s'):.2f} m/s | approx_kl {g('losses/approx_kl'):.4f} | "
              f"clipfrac {g('losses/clipfrac'):.3f} | explained_var {g('losses/explained_variance'):.3f}",
              flush=True)
        if self.draw_curve and time.time() - self._last_plot >= max(self.plot_every_s, 50.0 * self._plot_cost_s):
            self.plot()

    def plot(self) -> None:
        """Redraw ``learning_curve.png`` from ``progress.csv`` (a failure to plot never stops training)."""
        t0 = time.time()
        try:
            import smat.learning_curves  # in the try: it imports matplotlib, whose absence only costs the PNG

            smat.learning_curves.plot_run(self.csv_path, self.png_path, title=self._title)
        except Exception as exc:  # matplotlib missing or a broken font cache: say so, keep training
            print(f"warning: could not draw {self.png_path}: {type(exc).__name__}: {exc}", flush=True)
        self._last_plot = time.time()
        self._plot_cost_s = self._last_plot - t0

    def close(self) -> None:
        self.writer.close()
        self._csv.close()
        if self._columns is not None and self.draw_curve:
            self.plot()


def _clock(seconds: float) -> str:
    """``h:mm:ss`` (or ``?`` when unknown)."""
    if not math.isfinite(seconds):
        return "?"
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"
