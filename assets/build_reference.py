"""Build assets/reference_gait.csv, SMAT's default imitation reference, from the Fukuchi et al. (2018) means.

    python assets/build_reference.py            # reads assets/fukuchi2018_treadmill_1p26ms_mean.csv

Source: mean sagittal hip/knee/ankle angles every 2 % of the cycle, treadmill walking at 1.26 m/s (Fukuchi,
Fukuchi & Duarte 2018, PeerJ 6:e4640, CC BY 4.0; the credit lines are copied into the output). Steps:
1. signs to the model's: hip flexion +, knee flexion -> negative knee_angle, ankle dorsiflexion +;
2. the left leg is the right leg shifted by half a cycle;
3. a periodic 8-harmonic Fourier fit, resampled at 100 points (velocities later come from its derivative);
4. pelvis_tilt: a constant -12 deg (anterior tilt; OpenSim sign). The data's hip angles are thigh-relative-
   to-pelvis; with 12 deg of anterior tilt the thigh-to-vertical excursion is symmetric (+22 / -20 deg) and
   both heels reach the floor in double support. It matches the ~10-13 deg anterior pelvic tilt of normal
   walking. The model has no lumbar joint, so the trunk leans with the pelvis.
5. pelvis_ty: root height by forward kinematics of myolegs26 so that the lowest foot-mesh vertex touches the
   floor at every phase (smat_env.reference_root_height);
6. stride time 1.08 s (within the dataset's 1.05-1.1 s at this speed), speed 1.26 m/s.
"""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import smat_env  # noqa: E402

HERE = Path(__file__).resolve().parent
STRIDE_TIME_S = 1.08
SPEED_M_S = 1.26
N_OUT = 100


def main(src: Path = HERE / "fukuchi2018_treadmill_1p26ms_mean.csv", dst: Path = HERE / "reference_gait.csv") -> None:
    lines = src.read_text().splitlines()
    credit = [ln for ln in lines if ln.startswith("#")]
    rows = [ln for ln in lines if ln.strip() and not ln.startswith("#")]
    names = rows[0].split(",")
    data = np.array([[float(x) for x in r.split(",")] for r in rows[1:]])
    col = {n: data[:, i] for i, n in enumerate(names)}
    keep = col["pct"] < 100  # 100 % repeats 0 %
    pct = col["pct"][keep] / 100.0
    right = {"hip_flexion": np.deg2rad(col["hip_flex_deg"][keep]),
             "knee_angle": -np.deg2rad(col["knee_flex_deg"][keep]),
             "ankle_angle": np.deg2rad(col["ankle_dorsi_deg"][keep])}
    a = smat_env._fourier_design(pct, smat_env._FOURIER_HARMONICS)
    coef = {k: np.linalg.lstsq(a, v, rcond=None)[0] for k, v in right.items()}
    phase = np.arange(N_OUT) / N_OUT
    ev = lambda k, ph: smat_env._fourier_design(ph % 1.0, smat_env._FOURIER_HARMONICS) @ coef[k]  # noqa: E731
    samples = {}
    for k in right:
        samples[f"{k}_r"] = ev(k, phase)
        samples[f"{k}_l"] = ev(k, phase + 0.5)
    samples["pelvis_tilt"] = np.full(N_OUT, smat_env.DEFAULT_PELVIS_TILT_RAD)
    samples["pelvis_ty"] = np.zeros(N_OUT)
    provisional = smat_env.fit_reference(samples, STRIDE_TIME_S, SPEED_M_S, str(src))
    samples["pelvis_ty"] = smat_env.reference_root_height(smat_env.cached_model(False), provisional, N_OUT)

    header = ["# SMAT default reference gait: one cycle (0 = right heel strike), built by assets/build_reference.py",
              "# from the mean curves below; angles in rad in myolegs26 signs, pelvis_ty in m (see that script).",
              f"# speed_m_s: {SPEED_M_S}", f"# stride_time_s: {STRIDE_TIME_S}", "# Source credit:"] + credit
    cols = ["time"] + list(smat_env.IMITATION_COORDS)
    out = np.column_stack([phase * STRIDE_TIME_S] + [samples[c] for c in smat_env.IMITATION_COORDS])
    body = [",".join(cols)] + [",".join(f"{x:.6f}" for x in row) for row in out]
    dst.write_text("\n".join(header + body) + "\n")
    print(f"wrote {dst} ({N_OUT} rows); pelvis_ty {samples['pelvis_ty'].min():.3f}-{samples['pelvis_ty'].max():.3f} m")


if __name__ == "__main__":
    main()
