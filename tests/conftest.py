"""Make the repository root importable (tests import smat_env, the stage scripts, deploy_exo, evaluate)."""

import os
import sys
from pathlib import Path

# Offscreen rendering: pick EGL before any test imports mujoco (it reads MUJOCO_GL at import).
if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
