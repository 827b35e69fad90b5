"""Shared test setup: the repository root on sys.path (tests import smat_env, the stage scripts, deploy_exo,
evaluate), EGL for offscreen rendering, and the session fixture ``chain``: tiny Stage 1 -> 4 checkpoints
plus the ablation checkpoints, trained once and used by the training and evaluation tests."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

# Offscreen rendering: pick EGL before any test imports mujoco (it reads MUJOCO_GL at import).
if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

TINY = ["--num-envs", "2", "--num-steps", "32", "--total-timesteps", "64", "--env-workers", "0"]


def run_script(name, *args, cwd, check=True, env_extra=None, module_runner=None):
    env = dict(os.environ, PYTHONPATH=str(ROOT), MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    env.update(env_extra or {})
    cmd = (module_runner or [sys.executable]) + [str(ROOT / f"{name}.py"), *map(str, args)]
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    if check and proc.returncode != 0:
        raise AssertionError(f"{name} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc


def load(path):
    return torch.load(path, map_location="cpu", weights_only=True)


@pytest.fixture(scope="session")
def chain(tmp_path_factory):
    """Stage 1 -> 2 -> 3 -> 4 at a tiny budget (one PPO iteration each), plus the ablation checkpoints."""
    d = tmp_path_factory.mktemp("chain")
    common = TINY + ["--run-dir", d / "runs"]
    run_script("stage1_gait", *common, "--save", d / "stage1.pt", cwd=d)
    run_script("stage2_mass", *common, "--load", d / "stage1.pt", "--save", d / "stage2.pt", cwd=d)
    run_script("stage3_exo", *common, "--load", d / "stage2.pt", "--save", d / "stage3.pt", cwd=d)
    run_script("stage4_coadapt", *common, "--load", d / "stage3.pt", "--save", d / "stage4.pt", cwd=d)
    out = run_script("stage4_coadapt", *common, "--load", d / "stage2.pt", "--save", d / "stage4_no_stage3.pt", cwd=d)
    assert "starts from scratch" in out.stdout
    run_script("stage4_coadapt", *common, "--load", d / "stage2.pt", "--weights", "r_exo", "0",
               "--save", d / "stage4_no_rexo.pt", cwd=d)
    return d
