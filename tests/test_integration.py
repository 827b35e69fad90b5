"""Train -> export -> deploy (dry run on simulated motors) -> analyse: the pieces agree on the policy file,
the 18-number observation and the deployment log's columns."""

import json

import numpy as np

import deploy_exo
import evaluate
import smat.export
import smat_env


def test_stage4_policy_exported_deployed_and_analysed(chain, tmp_path):
    policy = tmp_path / "exo_policy.npz"
    assert deploy_exo.main(["--export", str(chain / "stage4.pt"), "--policy", str(policy)]) == 0
    # the exported NumPy policy is the checkpoint's
    np.testing.assert_allclose(smat_env.ExoPolicy.load(policy)(np.linspace(-1, 1, 18)),
                               smat.export.exo_policy_from_checkpoint(chain / "stage4.pt")(np.linspace(-1, 1, 18)))
    log = tmp_path / "logs" / "S1" / "10Nm.csv"
    log.parent.mkdir(parents=True)
    # --stale-ticks 10: this VM's host sometimes stalls the guest for ~0.1 s (a stall longer than the motor
    # watchdog also restarts the soft start, so the assist stretches may be cut: one cycle per leg suffices)
    rc = deploy_exo.main(["--limit", "10", "--dry-run", "--yes", "--controller", "policy", "--policy", str(policy),
                          "--duration", "9", "--log", str(log), "--stale-ticks", "10"])
    assert rc == 0
    out = tmp_path / "eval"
    assert evaluate.main(["trial", "--logs-dir", str(tmp_path / "logs"), "--out-dir", str(out),
                          "--min-cycles", "1"]) == 0
    numbers = json.loads((out / "trial_metrics.json").read_text())
    text = json.dumps(numbers)
    assert "S1" in text
    rows = log.read_text().splitlines()
    header = rows[0].split(",")
    for col in evaluate.LOG_COLUMNS.values():
        assert col in header  # evaluate reads exactly what deploy_exo writes
    assert any(line.split(",")[header.index("state")] in evaluate.LOG_ACTIVE_STATES for line in rows[1:])
    taus = np.array([[float(line.split(",")[header.index(c)]) for c in ("tau_r_nm", "tau_l_nm")] for line in rows[1:]])
    assert np.nanmax(np.abs(taus)) <= 10.0 + 1e-9
