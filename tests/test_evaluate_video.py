"""`evaluate.py video`: the torque overlay drawn where it says, and a few frames rendered offscreen into a real
MP4 and PNG strip from a tiny Stage 4 checkpoint (small frames, few of them: fast)."""

import numpy as np
import pytest
from PIL import Image

import evaluate


def test_torque_overlay_bars_show_sign_and_size():
    h, w = 240, 320
    frame = np.zeros((h, w, 3), np.uint8)
    info = dict(t_s=1.0, episode=0, fell=False, tau_nm=np.array([12.5, -25.0]), tau_max_nm=25.0)
    out = evaluate.draw_torque_overlay(frame, info, "Stage 4")
    assert out.shape == frame.shape and out.dtype == np.uint8
    blue, orange = np.array(evaluate.OVERLAY_COLORS["r"]), np.array(evaluate.OVERLAY_COLORS["l"])

    def colored_columns(color):
        hit = np.all(np.abs(out.astype(int) - color) <= 2, axis=2)
        hit[:, :60] = False  # the row names are written in the same colour
        return np.flatnonzero(hit.any(axis=0))

    cx, half = w // 2, int(0.3 * w)
    r_cols, l_cols = colored_columns(blue), colored_columns(orange)
    # right: +12.5 of 25 N m -> half a bar to the right (flexion); left: -25 -> a full bar to the left
    assert r_cols.min() >= cx - 1 and r_cols.max() == pytest.approx(cx + half / 2, abs=2)
    assert l_cols.max() <= cx + 1 and l_cols.min() == pytest.approx(cx - half, abs=2)
    fell = evaluate.draw_torque_overlay(frame, dict(info, fell=True), "Stage 4")
    assert np.any(np.all(fell == (255, 80, 80), axis=2)) and not np.any(np.all(out == (255, 80, 80), axis=2))


def test_video_job_renders_frames_offscreen(chain, tmp_path, capsys):
    import imageio.v2 as imageio  # requirements.txt: imageio + imageio-ffmpeg (ships its own ffmpeg)

    out = tmp_path / "v" / "stage4.mp4"
    args = ["video", "--checkpoint", str(chain / "stage4.pt"), "--seconds", "1", "--fps", "5",
            "--width", "128", "--height", "96", "--strip-frames", "3", "--out", str(out)]
    assert evaluate.main(args) == 0
    reader = imageio.get_reader(out)
    frames = [f for f in reader]
    reader.close()
    assert len(frames) == 5 and frames[0].shape == (96, 128, 3)  # 1 s at 5 fps
    assert np.std(frames[0]) > 5  # a rendered scene, not a blank frame
    with Image.open(tmp_path / "v" / "stage4_strip.png") as im:
        assert im.format == "PNG" and im.size == (3 * 64, 48)
    text = capsys.readouterr().out
    assert "5 frames" in text and "wrote" in text
    assert not list((tmp_path / "v").glob(".*tmp*"))


@pytest.mark.parametrize("extra,message", [
    (["--fps", "7"], "must divide the 50 Hz control rate"),
    (["--out", "v.avi"], "must name an .mp4 file"),
    (["--seconds", "0.5"], "at least 1 s"),
    (["--width", "32"], "at least 64 px"),
])
def test_video_bad_input(tmp_path, capsys, extra, message):
    args = ["video", "--checkpoint", str(tmp_path / "missing.pt"), "--out", str(tmp_path / "v.mp4")] + extra
    assert evaluate.main(args) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_video_missing_checkpoint(tmp_path, capsys):
    assert evaluate.main(["video", "--checkpoint", str(tmp_path / "missing.pt"), "--out", str(tmp_path / "v.mp4")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err
