"""The safety pipeline, the checks, the controllers, the CLI's refusals, scheduling, the log and the export."""

import math
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import deploy_exo as d
import exo_device.operator as op
import exo_device.x8_motors as x8
from exo_device.contract import EXO_OBS_DIM, ExoObsHistory, ExoPolicy

any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
limits = st.floats(0.0, d.TAU_MAX_PEAK_NM)
kts = st.floats(1.5, 4.0)


def make_policy(seed=0, scale=1.0) -> ExoPolicy:
    rng = np.random.default_rng(seed)
    shapes = [(128, EXO_OBS_DIM), (64, 128), (2, 64)]
    weights = [(rng.normal(0, scale / math.sqrt(i), (o, i)), rng.normal(0, 0.1, o)) for o, i in shapes]
    return ExoPolicy(weights, rng.normal(0, 0.1, EXO_OBS_DIM), rng.uniform(0.5, 2.0, EXO_OBS_DIM))


# ---- |commanded torque| <= limit, whatever the controller says ----
@given(limit=limits, kt=kts, rate=st.floats(0.1, 1e5),
       outputs=st.lists(st.tuples(any_float, any_float, st.floats(-2.0, 3.0) | any_float), min_size=1, max_size=30))
def test_commanded_torque_never_exceeds_limit(limit, kt, rate, outputs):
    shaper = d.TorqueShaper(limit, kt, rate)
    for u_r, u_l, gain in outputs:
        cmd = shaper.shape([u_r, u_l], gain)
        assert np.all(np.abs(cmd.tau_nm) <= limit)
        assert np.all(np.abs(cmd.iq_counts) <= shaper.max_counts)
        assert np.array_equal(cmd.tau_nm, d.torque_of_counts(cmd.iq_counts, kt))  # what is logged is what is sent
        assert cmd.finite == (math.isfinite(u_r) and math.isfinite(u_l))


@given(limit=limits, kt=kts)
def test_largest_current_is_within_limit(limit, kt):
    n = d.max_current_counts(limit, kt)
    assert 0 <= n <= x8.INT16_MAX
    assert d.torque_of_counts(n, kt) <= limit
    assert d.torque_of_counts(n + 1, kt) > limit or n == x8.INT16_MAX


class FakeMotors:
    """Stands in for MotorPair: fixed readings, records every current command."""

    ids = (1, 2)

    def __init__(self):
        self.sample = x8.MotorSample(angle_counts=0, speed_dps=10, iq_a=0.0, temp_c=30, voltage_v=48.0, error_flags=0)
        self.commands, self.offs, self.k = [], 0, 0

    def poll(self):
        self.k += 1  # a moving angle, so the frozen-encoder check stays quiet
        return [dataclass_replace(self.sample, angle_counts=self.k),
                dataclass_replace(self.sample, angle_counts=-self.k)]

    def command_current(self, counts):
        self.commands.append(list(counts))

    def motors_off(self):
        self.offs += 1
        return [True, True]


def dataclass_replace(obj, **kw):
    import dataclasses
    return dataclasses.replace(obj, **kw)


class ScriptedController:
    name = "scripted"

    def __init__(self, outputs):
        self.outputs = list(outputs)

    def reset(self, hip):
        pass

    def __call__(self, hip):
        return np.array(self.outputs.pop(0) if self.outputs else (0.0, 0.0))


@settings(max_examples=60, deadline=None)
@given(limit=limits, kt=kts, signs=st.tuples(st.sampled_from([1, -1]), st.sampled_from([1, -1])),
       outputs=st.lists(st.tuples(any_float, any_float), min_size=1, max_size=40))
def test_loop_never_sends_more_than_the_limit(limit, kt, signs, outputs):
    """Through the whole loop (signs, ramp, the fault on NaN): every current sent stays within the limit."""
    motors = FakeMotors()
    loop = d.DeployLoop(motors, ScriptedController(outputs), d.TorqueShaper(limit, kt, 1e5),
                        d.Calibration([0.0, 0.0], signs, kt), d.LoopSettings(zero_ticks=0, ramp_s=0.1))
    for _ in range(len(outputs)):
        if not loop.tick():
            break
    for counts in motors.commands:
        assert all(abs(d.torque_of_counts(c, kt)) <= limit for c in counts)
    if any(not (math.isfinite(a) and math.isfinite(b)) for a, b in outputs):
        assert loop.state is op.LoopState.FAULT and loop.fault.code == "non_finite_output"
        assert motors.offs >= 1 and np.all(loop.commanded_torque_nm == 0)


# ---- the pipeline's steps, in order ----
def test_pipeline_steps():
    kt = 2.5
    shaper = d.TorqueShaper(limit_nm=10.0, kt_nm_per_a=kt, rate_limit_nm_per_s=1e6)
    cmd = shaper.shape([0.5, -3.0], gain=1.0)  # clip, then x limit
    assert np.allclose(cmd.tau_nm, [5.0, -10.0])
    assert list(cmd.iq_counts) == [200, -400]  # current = tau / K_T in 0.01 A
    shaper.reset()
    assert np.allclose(shaper.shape([1.0, 1.0], gain=0.25).tau_nm, [2.5, 2.5])  # soft-start gain after the limit


def test_nan_is_rejected_before_anything_else():
    shaper = d.TorqueShaper(10.0, 2.5, 1e6)
    shaper.shape([1.0, 1.0], 1.0)
    for bad in ([math.nan, 0.2], [0.2, math.inf], [-math.inf, math.nan]):
        cmd = shaper.shape(bad, 1.0)
        assert not cmd.finite and np.array_equal(cmd.u, [0.0, 0.0])


def test_rate_limit():
    shaper = d.TorqueShaper(limit_nm=20.0, kt_nm_per_a=2.0, rate_limit_nm_per_s=150.0)  # 3 N m per tick
    steps = [shaper.shape([1.0, -1.0], 1.0).tau_nm.copy() for _ in range(8)]
    assert np.allclose([s[0] for s in steps], [3, 6, 9, 12, 15, 18, 20, 20])
    assert np.allclose([s[1] for s in steps], [-3, -6, -9, -12, -15, -18, -20, -20])


def test_quantising_never_adds_torque():
    shaper = d.TorqueShaper(limit_nm=10.0, kt_nm_per_a=3.0, rate_limit_nm_per_s=1e6)
    cmd = shaper.shape([0.999, -0.999], 1.0)
    assert np.all(np.abs(cmd.tau_nm) <= 9.99) and list(cmd.iq_counts) == [333, -333]


def test_zero_limit_means_zero_torque():
    shaper = d.TorqueShaper(0.0, 2.5, 150.0)
    assert np.all(shaper.shape([1.0, -1.0], 1.0).tau_nm == 0)
    assert np.all(d.DofcController(5.0, 0.25, 0.0)(np.array([0.5, -0.5, 0, 0])) == 0)


# ---- the checks ----
def sample(**kw):
    base = dict(angle_counts=0, speed_dps=0, iq_a=0.0, temp_c=30, voltage_v=48.0, error_flags=0)
    return x8.MotorSample(**{**base, **kw})


def test_stale_replies_after_consecutive_misses_only():
    check = d.StaleReplies(max_missed=3)
    ok = sample()
    assert check.check([None, ok], (1, 2)) is None
    assert check.check([None, ok], (1, 2)) is None
    assert check.check([ok, ok], (1, 2)) is None  # a reply resets the count
    for _ in range(2):
        assert check.check([ok, None], (1, 2)) is None
    fault = check.check([ok, None], (1, 2))
    assert fault.code == "stale_reply" and "left motor (id 2)" in fault.message


def test_frozen_encoder():
    check = d.FrozenEncoder(max_ticks=3)
    assert all(check.check([sample(angle_counts=k), sample(angle_counts=-k)], (1, 2)) is None for k in range(5))
    results = [check.check([sample(angle_counts=7), sample(angle_counts=-7 - k)], (1, 2)) for k in range(4)]
    assert results[:3] == [None, None, None]
    assert results[3].code == "frozen_encoder" and "right motor (id 1)" in results[3].message


def _frozen_fault_at(speeds_dps, max_ticks=50, side=1):
    """Feed an unchanged angle with these speeds on ``side`` (the other side moving); the index that faults."""
    check = d.FrozenEncoder(max_ticks)
    for k, v in enumerate(speeds_dps):
        moving = sample(angle_counts=k * 60, speed_dps=30)
        stuck = sample(angle_counts=1234, speed_dps=v)
        fault = check.check([moving, stuck] if side == 1 else [stuck, moving], (1, 2))
        if fault is not None:
            return k, fault
    return None, None


def test_frozen_encoder_fast_when_the_motor_says_the_hip_moves():
    # the first reading sets the angle; its 3rd repeat with |speed| > 30 deg/s faults
    k, fault = _frozen_fault_at([120, 120, -45, 31, 200])
    assert k == 3 and fault.code == "frozen_encoder" and "left motor (id 2)" in fault.message
    assert "while its speed reads 31 deg/s" in fault.message
    k, _ = _frozen_fault_at([0, 31, 31, 31], side=0)
    assert k == 3  # the speed of the first reading does not matter: nothing to compare it with yet


def test_frozen_encoder_fast_rule_needs_the_speed_above_30_on_three_repeats_in_a_row():
    assert _frozen_fault_at([100, 100, 30, 100, 100, 29, 100, -100]) == (None, None)  # 30 itself is not above
    k, _ = _frozen_fault_at([100, 100, 30, 100, 100, 100])
    assert k == 5
    # standing still (speeds below 30) with an unchanged angle: only the slow rule, after max_ticks repeats
    k, fault = _frozen_fault_at([5, -20, 30, 0] * 20, max_ticks=50)
    assert k == 50 and "for 50 ticks" in fault.message and "speed" not in fault.message


def test_frozen_encoder_ignores_missing_readings_and_a_moving_angle():
    check = d.FrozenEncoder(max_ticks=50)
    for k in range(20):  # fast hips whose angle changes are fine, and a missing reply counts for nothing
        samples = [sample(angle_counts=100 * k, speed_dps=300), None if k % 2 else sample(angle_counts=5, speed_dps=0)]
        assert check.check(samples, (1, 2)) is None
    check.reset()
    assert [check.check([sample(angle_counts=1, speed_dps=90), None], (1, 2)) for _ in range(3)] == [None] * 3
    assert check.check([None, None], (1, 2)) is None  # a stalled tick: no reading, no count
    assert check.check([sample(angle_counts=1, speed_dps=90), None], (1, 2)).code == "frozen_encoder"


def test_windows_temperature_and_flags():
    assert d.check_angle_window(math.radians(69.9), 0, (-35, 70)) is None
    assert d.check_angle_window(math.radians(70.5), 0, (-35, 70)).code == "angle_window"
    assert d.check_angle_window(math.radians(-36), 1, (-35, 70)).code == "angle_window"
    assert d.check_velocity_window(math.radians(399), 0, 400) is None
    assert d.check_velocity_window(math.radians(-401), 1, 400).code == "velocity_window"
    assert d.check_temperature(sample(temp_c=70), 0, (1, 2), 70) is None
    assert d.check_temperature(sample(temp_c=71), 0, (1, 2), 70).code == "over_temperature"
    assert d.check_motor_error(sample(), 0, (1, 2)) is None
    fault = d.check_motor_error(sample(error_flags=0x0100), 1, (1, 2))
    assert fault.code == "motor_error" and "overspeed" in fault.message


# ---- calibration ----
def test_calibration_zero_and_signs():
    cal = d.Calibration([100.0, -50.0], (1, -1), 2.5)
    hip = cal.hip_state([sample(angle_counts=11000, speed_dps=30), sample(angle_counts=-6000, speed_dps=30)])
    assert np.allclose(np.degrees(hip), [10.0, 10.0, 30.0, -30.0])


def test_standing_zero_averages_and_refuses_motion():
    zero = d.StandingZero(ticks=4)
    for k in range(4):
        zero.add([sample(angle_counts=1000 + k), sample(angle_counts=-2000)])
    assert zero.done and np.allclose(zero.result(), [10.015, -20.0])
    moving = d.StandingZero(ticks=2)
    moving.add([sample(angle_counts=0), sample()])
    moving.add([sample(angle_counts=500), sample()])
    with pytest.raises(ValueError, match="right hip moved while zeroing"):
        moving.result()


# ---- controllers ----
def test_policy_controller_builds_the_training_observation():
    policy = make_policy()
    ctrl = d.PolicyController(policy)
    ref = ExoObsHistory()
    states = np.random.default_rng(1).normal(0, 0.5, (6, 4))
    ctrl.reset(states[0])
    ref.reset(*states[0])
    for s in states:
        u = ctrl(s)
        ref.push_state(*s)
        obs = ref.observation()
        assert np.allclose(u, policy(obs))
        ref.push_action(*np.clip(u, -1, 1))
        assert np.array_equal(ctrl.history.observation()[12:14], np.clip(u, -1, 1))


def test_dofc_is_delayed_output_feedback():
    kappa, delay_s, limit = 5.0, 0.1, 10.0  # 5 ticks
    ctrl = d.DofcController(kappa, delay_s, limit)
    qs = np.linspace(-0.4, 0.6, 12)
    ctrl.reset(np.zeros(4))
    outs = [ctrl(np.array([q, -q, 0.0, 0.0])) for q in qs]
    for k, u in enumerate(outs):
        y = math.sin(qs[k - 5]) - math.sin(-qs[k - 5]) if k >= 5 else 0.0
        assert np.allclose(u, [kappa * y / limit, -kappa * y / limit])


def test_zero_controller():
    assert np.array_equal(d.ZeroController()(np.ones(4)), [0.0, 0.0])


# ---- scheduling on absolute deadlines ----
class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t

    def sleep(self, s):
        self.t += s


def test_real_time_loop_keeps_absolute_deadlines_and_counts_overruns():
    clock = FakeClock()
    rt = d.RealTimeLoop(0.02, clock=clock, sleep=clock.sleep)
    starts, work = [], {3: 0.05}  # tick 3 takes 50 ms: two and a half periods

    def tick(period):
        starts.append(clock.t - 100.0)
        clock.t += work.get(len(starts) - 1, 0.001)
        return len(starts) < 8

    rt.run(tick)
    assert np.allclose(starts[:4], [0.0, 0.02, 0.04, 0.06])
    assert np.allclose(starts[4:], [0.12, 0.14, 0.16, 0.18])  # missed slots skipped, no burst to catch up
    assert rt.overruns == 1 and rt.ticks == 8


# ---- command-line refusals ----
@pytest.mark.parametrize("argv, message", [
    (["--limit", "30"], "limit 30 N·m exceeds the X8-25 peak of 25 N·m"),
    (["--limit", "-1"], "limit -1 N·m is negative"),
    (["--limit", "nan"], "limit nan N·m is not a finite number"),
    ([], "--limit is required"),
    (["--limit", "10", "--kt", "0.5", "--controller", "zero"], "torque constant 0.5 N·m/A is outside"),
    (["--limit", "10", "--left-id", "1", "--controller", "zero"], "both 1"),
    (["--limit", "10", "--right-id", "40", "--controller", "zero"], "--right-id 40 is not a MyActuator motor ID"),
    (["--limit", "10", "--inject", "stale_reply", "--controller", "zero"], "--inject works only with --dry-run"),
    (["--limit", "10", "--policy", "missing.npz"], "exo policy file not found: missing.npz"),
    (["--limit", "10", "--angle-window-deg", "50", "-20", "--controller", "zero"], "is empty"),
    (["--limit", "10", "--motor-watchdog-ms", "10", "--controller", "zero"], "--motor-watchdog-ms 10 must be"),
    (["--limit", "10", "--ramp-s", "0", "--controller", "zero"], "--ramp-s 0 must be at least 0.1 s"),
    (["--limit", "10", "--reply-timeout-ms", "15", "--controller", "zero"], "leaves no time"),
    (["--limit", "10", "--duration", "-3", "--controller", "zero"], "--duration must be a positive"),
])
def test_bad_input_is_refused_with_a_clear_message(argv, message, capsys):
    assert d.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_the_default_policy_and_a_missing_policys_hint(tmp_path, monkeypatch, capsys):
    """--policy left out: exo_policy.npz here, else the main job's smat_run/exo_policy.npz, else the shipped
    checkpoints/exo_policy.npz; a hint names a file that exists or the one command that makes it."""
    monkeypatch.chdir(tmp_path)
    here, run, shipped = Path("exo_policy.npz"), Path("smat_run/exo_policy.npz"), tmp_path / "ckpt" / "exo_policy.npz"
    monkeypatch.setattr(d, "DEFAULT_POLICIES", (here, run, shipped))
    assert d.main(["--limit", "10"]) == 2  # none exists
    assert "--export checkpoints/stage4.pt --policy exo_policy.npz" in capsys.readouterr().err
    chosen = []
    for made in (shipped, run, here):  # each one made wins over those made before it
        made.parent.mkdir(parents=True, exist_ok=True)
        made.write_bytes(b"")
        args = d.Args(limit_nm=10.0)
        d.validate(args)
        chosen.append(args.policy)
    assert chosen == [shipped, run, here]
    assert d.main(["--limit", "10", "--policy", "missing.npz"]) == 2
    assert "pass --policy exo_policy.npz" in capsys.readouterr().err
    args = d.Args(export=Path("s4.pt"))
    d.validate(args)
    assert args.policy == here  # what --export writes when --policy is left out


def test_the_shipped_policy_exists_and_loads():
    """checkpoints/exo_policy.npz, the device's default on a fresh clone, is an exported policy."""
    policy = ExoPolicy.load(d.DEFAULT_POLICIES[2])
    assert policy(np.zeros(EXO_OBS_DIM)).shape == (2,)


def test_limit_at_the_peak_and_zero_are_accepted():
    for limit in (0.0, 25.0):
        d.validate(d.Args(limit_nm=limit, controller="zero"))


# ---- the log ----
def test_log_is_on_disk_within_a_second_while_running(tmp_path):
    path = tmp_path / "ticks.csv"
    with d.TickLog(path, source="device") as log:
        for k in range(5):
            log.write((0.02 * k, k, "assist", "RL") + (0.0,) * 16 + ("",))
            assert log.error is None
        time.sleep(d.LOG_FSYNC_EVERY_S + 0.4)
        lines = path.read_text().splitlines()  # read while the log is still open, as after a crash
        assert lines[0].split(",") == [name for name, _, _ in d.LOG_COLUMNS] and len(lines) == 6
        assert all(line.split(",")[-1] == "device" for line in lines[1:])  # every row names its source


def test_log_rows_must_match_the_header_and_name_a_known_source(tmp_path):
    with pytest.raises(ValueError, match="log source 'simulation'"):
        d.TickLog(tmp_path / "x.csv", source="simulation")
    with d.TickLog(tmp_path / "ticks.csv", source="dry-run") as log:
        with pytest.raises(ValueError, match="expected 21"):
            log.write((0.0, 0, "assist"))


# ---- export ----
def _checkpoint(path, policy_seed=0):
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(policy_seed)
    exo = {"log_std": torch.zeros(2)}
    for i, (o, n) in zip((0, 2, 4), [(128, 18), (64, 128), (2, 64)]):
        exo[f"mean_net.{i}.weight"] = torch.tensor(rng.normal(0, 1 / math.sqrt(n), (o, n)), dtype=torch.float32)
        exo[f"mean_net.{i}.bias"] = torch.tensor(rng.normal(0, 0.1, o), dtype=torch.float32)
    norm = {"mean": torch.tensor(rng.normal(0, 0.3, 18), dtype=torch.float64),
            "var": torch.tensor(rng.uniform(0.2, 3.0, 18), dtype=torch.float64), "count": 1000.0, "clip": 10.0,
            "epsilon": 1e-8}
    torch.save({"version": 1, "stage": 4, "human": {}, "exo": exo, "critic": {}, "normalizer": {"exo": norm},
                "args": {}, "global_step": 0, "optimizer": {}}, path)
    return exo, norm


def test_export_writes_an_npz_that_matches_the_checkpoint(tmp_path, capsys):
    torch = pytest.importorskip("torch")
    ckpt, out = tmp_path / "stage4.pt", tmp_path / "exo_policy.npz"
    exo, norm = _checkpoint(ckpt)
    assert d.main(["--export", str(ckpt), "--policy", str(out)]) == 0
    assert "NumPy vs torch max |du|" in capsys.readouterr().out
    policy = ExoPolicy.load(out)
    obs = np.random.default_rng(3).normal(0, 1, (16, 18))
    x = np.clip((obs - norm["mean"].numpy()) / np.sqrt(norm["var"].numpy() + 1e-8), -10, 10)
    h = torch.tanh(torch.tensor(x, dtype=torch.float32) @ exo["mean_net.0.weight"].T + exo["mean_net.0.bias"])
    h = torch.tanh(h @ exo["mean_net.2.weight"].T + exo["mean_net.2.bias"])
    u = torch.clamp(h @ exo["mean_net.4.weight"].T + exo["mean_net.4.bias"], -1, 1).numpy()
    assert np.allclose(policy(obs), u, atol=1e-5)


def test_export_of_a_checkpoint_without_exo_actor_is_refused(tmp_path, capsys):
    torch = pytest.importorskip("torch")
    ckpt = tmp_path / "stage2.pt"
    torch.save({"version": 1, "stage": 2, "human": {}, "exo": None, "critic": {}, "normalizer": {}, "args": {},
                "global_step": 0, "optimizer": {}}, ckpt)
    assert d.main(["--export", str(ckpt), "--policy", str(tmp_path / "x.npz")]) == 2
    err = capsys.readouterr().err
    assert f"cannot export {ckpt}" in err and "Traceback" not in err  # smat_env's reason follows


def test_exo_export_runs_on_its_own_and_a_checkpoint_is_not_an_exported_policy(tmp_path, capsys):
    pytest.importorskip("torch")
    import smat.export

    ckpt, out = tmp_path / "stage4.pt", tmp_path / "exo_policy.npz"
    _checkpoint(ckpt)
    assert smat.export.main([str(ckpt), "--policy", str(out)]) == 0
    assert "NumPy vs torch max |du|" in capsys.readouterr().out
    obs = np.random.default_rng(4).normal(0, 1, (16, 18))
    assert np.array_equal(ExoPolicy.load(out)(obs), smat.export.exo_policy_from_checkpoint(ckpt)(obs))
    # exo_device.contract (NumPy only) does not read a .pt: it says which command does
    with pytest.raises(ValueError, match=r"stage checkpoint, not an exported policy: export it with 'python "
                                         r"-m smat\.export "):
        ExoPolicy.load(ckpt)
    assert smat.export.main([str(tmp_path / "missing.pt"), "--policy", str(tmp_path / "m.npz")]) == 2
    assert "smat.export: cannot export" in capsys.readouterr().err and not (tmp_path / "m.npz").exists()


def test_deploy_module_does_not_import_torch():
    import subprocess
    import sys
    code = "import sys, deploy_exo; sys.exit(1 if 'torch' in sys.modules else 0)"
    root = __import__("pathlib").Path(d.__file__).resolve().parent
    env = {"PYTHONPATH": str(root), "PATH": ""}
    assert subprocess.run([sys.executable, "-c", code], cwd=root, env=env).returncode == 0
