"""The batched reward terms (smat_env.r_*_batch, used by the Warp backend) against their scalar definitions,
and the backend selection of make_vec_env, including a clear error when mujoco_warp is missing. None of
these tests needs mujoco_warp."""

import sys

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import smat_env as se

DT = se.CONTROL_DT_S
FLOATS = st.floats(-5.0, 5.0, allow_nan=False, width=64)
POSITIVE = st.floats(0.05, 5.0, allow_nan=False)


def rows(n, width):
    return arrays(np.float64, (n, width), elements=FLOATS)


def close(batched, scalar_rows):
    np.testing.assert_allclose(batched.numpy(), np.array(scalar_rows), rtol=1e-12, atol=1e-15)


T = torch.from_numpy
SETTINGS = settings(max_examples=40, deadline=None)


@SETTINGS
@given(v=arrays(np.float64, (5,), elements=FLOATS), target=POSITIVE)
def test_r_fwd(v, target):
    close(se.r_fwd_batch(T(v), target, DT), [se.r_fwd(x, target, DT) for x in v])


@SETTINGS
@given(a=rows(4, 26), a_prev=rows(4, 26))
def test_muscle_terms(a, a_prev):
    close(se.r_muscle_batch(T(a), DT), [se.r_muscle(x, DT) for x in a])
    close(se.r_delta_a_batch(T(a), T(a_prev), DT), [se.r_delta_a(x, y, DT) for x, y in zip(a, a_prev)])
    close(se.r_hip_act_batch(T(a[:, :8]), DT), [se.r_hip_act(x[:8], DT) for x in a])


@SETTINGS
@given(q=rows(3, 8), q_ref=rows(3, 8), w=arrays(np.float64, (8,), elements=st.floats(0, 2)), rho=POSITIVE)
def test_imitation_terms(q, q_ref, w, rho):
    close(se.r_qpos_batch(T(q), T(q_ref), T(w), DT), [se.r_qpos(x, y, w, DT) for x, y in zip(q, q_ref)])
    close(se.r_qvel_batch(T(q), T(q_ref), rho, T(w), DT), [se.r_qvel(x, y, rho, w, DT) for x, y in zip(q, q_ref)])


@SETTINGS
@given(u=rows(4, 2), u_prev=rows(4, 2), omega=rows(4, 2), alpha_d=POSITIVE, alpha=POSITIVE, beta=POSITIVE,
       lambda_s=POSITIVE, delta=st.floats(0, 1), omega_s=POSITIVE)
def test_exo_terms(u, u_prev, omega, alpha_d, alpha, beta, lambda_s, delta, omega_s):
    u[0] = 0.0  # sign(0) = 0 in both
    close(se.r_exo_stage3_batch(T(u), T(omega), DT, alpha_d),
          [se.r_exo_stage3(x, w, DT, alpha_d) for x, w in zip(u, omega)])
    close(se.r_exo_stage4_batch(T(u), T(omega), DT, alpha, beta, lambda_s, delta, omega_s),
          [se.r_exo_stage4(x, w, DT, alpha, beta, lambda_s, delta, omega_s) for x, w in zip(u, omega)])
    close(se.r_delta_tau_batch(T(u), T(u_prev), DT), [se.r_delta_tau(x, y, DT) for x, y in zip(u, u_prev)])


@SETTINGS
@given(f=arrays(np.float64, (4, 8), elements=st.floats(-3000, 3000)), bw=st.floats(300, 1500),
       foot=arrays(np.float64, (4, 2), elements=st.floats(-3000, 3000)), threshold=st.floats(0, 3))
def test_force_terms(f, bw, foot, threshold):
    close(se.r_constraint_batch(T(f), bw, DT), [se.r_constraint(x, bw, DT) for x in f])
    close(se.r_foot_batch(T(foot[:, 0]), T(foot[:, 1]), bw, DT, threshold),
          [se.r_foot(x, y, bw, DT, threshold) for x, y in foot])


def test_batched_terms_keep_float32():
    a = torch.rand(3, 26, dtype=torch.float32)
    assert se.r_muscle_batch(a, DT).dtype == torch.float32
    assert se.r_fwd_batch(a[:, 0], 1.25, DT).shape == (3,)


# ---- backend selection ------------------------------------------------------------------------------
def test_unknown_backend_is_one_line():
    with pytest.raises(ValueError, match="backend must be 'cpu' or 'warp', got 'gpu'") as e:
        se.make_vec_env(1, 2, backend="gpu")
    assert "\n" not in str(e.value)


def test_cpu_backend_rejects_warp_buffer_sizes():
    with pytest.raises(ValueError, match="need backend='warp'"):
        se.make_vec_env(1, 2, njmax=300)


def test_missing_mujoco_warp_is_one_clear_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "mujoco_warp", None)  # import mujoco_warp now raises ImportError
    with pytest.raises(ImportError, match="pip install -r requirements-gpu.txt") as e:
        se.make_vec_env(1, 2, backend="warp", device="cpu")
    assert "mujoco-warp" in str(e.value) and "\n" not in str(e.value)
