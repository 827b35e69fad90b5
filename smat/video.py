"""The ``video`` job's drawing of ``evaluate.py``: a checkpoint's deterministic rollout rendered from the side with
the exo torques drawn over every frame (``draw_torque_overlay``), written as an MP4 (H.264, imageio-ffmpeg) and a
PNG strip of frames (``write_video``). Offscreen rendering: MUJOCO_GL=egl (or osmesa without a GPU or EGL).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from exo_device.contract import CONTROL_DT_S, atomic_write
from smat.gait_analysis import EvaluationError
from smat.report import print_wrote
from smat.rollouts import simulate

OVERLAY_COLORS = {"r": (31, 119, 180), "l": (255, 127, 14)}  # tab:blue / tab:orange, as the figures


def _overlay_font(size: int):
    from PIL import ImageFont
    from matplotlib import font_manager

    try:  # DejaVu Sans ships with matplotlib and has Greek letters (τ)
        return ImageFont.truetype(font_manager.findfont("DejaVu Sans"), size)
    except (OSError, ValueError):
        return ImageFont.load_default()


def draw_torque_overlay(frame: np.ndarray, info: Mapping[str, Any], label: str, font=None) -> np.ndarray:
    """``frame`` (h, w, 3 uint8) with the exo torques drawn over it: per hip a bar from the centre line,
    right of it for flexion (+), left for extension, full length = tau_max; the torque in N·m beside it;
    top left the run label, time and episode; with ``info["fell"]`` a note that the episode ended in a fall
    and the state was reset to the reference."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(np.ascontiguousarray(frame))
    draw = ImageDraw.Draw(img, "RGBA")
    h, w = frame.shape[:2]
    font = font or _overlay_font(max(9, h // 32))
    pad, bar_h = max(4, h // 60), max(6, h // 28)
    draw.text((pad, pad), f"{label}   t = {info['t_s']:.2f} s   episode {info['episode'] + 1}", fill=(255, 255, 255),
              font=font)
    if info.get("fell"):
        draw.text((pad, pad + 2 * bar_h), "fell: the episode restarts from the reference",
                  fill=(255, 80, 80), font=font)
    box_top = h - pad - 2 * (bar_h + pad) - pad
    draw.rectangle([0, box_top, w, h], fill=(0, 0, 0, 150))
    cx, half = w // 2, int(0.3 * w)
    tau_max = float(info["tau_max_nm"])
    for k, side in enumerate("rl"):
        y0 = box_top + pad + k * (bar_h + pad)
        tau = round(float(info["tau_nm"][k]), 1) + 0.0  # -0.04 shows as +0.0, not -0.0
        length = int(round(half * (float(info["tau_nm"][k]) / tau_max if tau_max > 0 else 0.0)))
        draw.rectangle([cx - half, y0, cx + half, y0 + bar_h], outline=(160, 160, 160))
        x_a, x_b = sorted((cx, cx + length))
        draw.rectangle([x_a, y0, x_b, y0 + bar_h], fill=OVERLAY_COLORS[side] + (255,))
        name = "right hip" if side == "r" else "left hip"
        draw.text((pad, y0), name, fill=OVERLAY_COLORS[side], font=font)
        draw.text((cx + half + pad, y0), f"τ {tau:+5.1f} N·m", fill=(255, 255, 255), font=font)
    draw.line([cx, box_top + pad // 2, cx, h - pad // 2], fill=(255, 255, 255), width=1)
    draw.text((cx - half, box_top - bar_h - pad), f"← extension   exo torque (full bar = {tau_max:g} N·m)   flexion →",
              fill=(255, 255, 255), font=font)
    return np.asarray(img)


def _tmp_beside(path: Path) -> Path:
    # the encoder picks the container from the extension, so the temporary name keeps it
    return path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")


def write_video(policy: Any, checkpoint: Path, out: Path, *, seconds: float, seed: int, fps: int, width: int,
                height: int, strip_frames: int, strip_scale: float) -> dict[str, Any]:
    """Roll ``policy`` (the ``CheckpointPolicy`` of ``checkpoint``) out for ``seconds``, render every
    (50 / fps)-th step from the side at ``width`` x ``height`` px (multiples of 16) with the torque overlay into
    the MP4 ``out`` (H.264 via imageio-ffmpeg, written atomically) and ``strip_frames`` frames, scaled by
    ``strip_scale``, into a PNG strip beside it (``<name>_strip.png``); returns the rollout's facts and the
    outputs' paths."""
    import imageio.v2 as imageio
    from PIL import Image

    control_hz = round(1.0 / CONTROL_DT_S)
    every = control_hz // fps
    n_steps = int(round(seconds / CONTROL_DT_S))
    n_frames = (n_steps + every - 1) // every
    strip_at = set(np.linspace(0, n_frames - 1, min(strip_frames, n_frames)).round().astype(int).tolist())
    label = f"Stage {policy.stage}: {checkpoint.name}"
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    strip_path = out.with_name(f"{out.stem}_strip.png")
    tmp = _tmp_beside(out)
    font = _overlay_font(max(9, height // 32))
    thumbs: list[np.ndarray] = []
    state = {"frames": 0}
    print(f"video: {label}, {seconds:g} s at {fps} fps = {n_frames} frames of {width}x{height} px", flush=True)

    def on_step(step: int, env: Any, info: dict) -> None:
        state["fell"] = state.get("fell", False) or info["fell"]
        if step % every:
            return
        info = dict(info, fell=state.pop("fell"))  # a fall since the last frame: this frame shows the reset
        try:
            frame = env.render()
        except Exception as exc:  # no GL context: say what to set instead of a GL traceback
            raise EvaluationError(f"video: offscreen rendering failed ({type(exc).__name__}: "
                                  f"{str(exc).splitlines()[0][:120] if str(exc) else 'no detail'}); set "
                                  "MUJOCO_GL=egl (GPU or Mesa EGL) or MUJOCO_GL=osmesa (CPU) before starting") from None
        frame = draw_torque_overlay(frame, info, label, font)
        writer.append_data(frame)
        if state["frames"] in strip_at:
            thumbs.append(np.asarray(Image.fromarray(frame).resize(
                (max(1, int(width * strip_scale)), max(1, int(height * strip_scale))), Image.LANCZOS)))
        state["frames"] += 1
        if state["frames"] % 50 == 0:
            print(f"  video: {state['frames']}/{n_frames} frames", flush=True)

    writer = imageio.get_writer(tmp, format="FFMPEG", mode="I", fps=fps, codec="libx264",
                                pixelformat="yuv420p", macro_block_size=16, ffmpeg_log_level="error")
    try:
        with writer:
            run = simulate(policy, policy.stage, seconds, seed, policy.env_overrides,
                           render_size=(height, width), on_step=on_step)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    strip = np.concatenate(thumbs, axis=1)
    atomic_write(strip_path, lambda f: Image.fromarray(strip).save(f, format="PNG"))
    facts = dict(checkpoint=str(checkpoint), stage=policy.stage, seconds=seconds, fps=fps,
                 frames=state["frames"], size_px=[width, height], episodes=len(run["episode_lengths"]),
                 falls=int(sum(run["episode_ended"])), tau_max_nm=run["tau_max_nm"],
                 max_abs_tau_nm=float(np.max(np.abs(run["tau"]))) if run["tau"].size else 0.0)
    print(f"{label}: {facts['frames']} frames, {facts['episodes']} episode(s), {facts['falls']} fall(s), "
          f"peak |τ| {facts['max_abs_tau_nm']:.2f} N·m of {facts['tau_max_nm']:g}")
    print_wrote([out, strip_path])
    return dict(facts, outputs={"mp4": str(out), "strip": str(strip_path)})
