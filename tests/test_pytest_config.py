"""The suite's own pytest configuration (pytest.ini): a skipped test says why in the summary, so "2 skipped"
never hides that, e.g., the Warp tests did not run for want of requirements-gpu.txt."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_skipped_tests_print_their_reason(tmp_path):
    (tmp_path / "test_skips.py").write_text(
        "import pytest\n\n\ndef test_needs_a_gpu():\n    pytest.skip('no GPU package here (a made-up reason)')\n")
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-c",
                           str(ROOT / "pytest.ini"), "--rootdir", str(tmp_path), str(tmp_path / "test_skips.py")],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "SKIPPED [1] test_skips.py:5: no GPU package here (a made-up reason)" in proc.stdout
