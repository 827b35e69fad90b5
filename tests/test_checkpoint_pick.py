"""The recovered rule (smat/checkpoint_pick.py, `evaluate.py pick`): which kept Stage 4 copy, from the run's own
training curve, with the authors' saturation rule on top and the controls at the same step."""

import json

import pytest

import evaluate as ev
from smat import checkpoint_pick as cp
from smat.train import keep_checkpoint

STEP = 65536


def write_progress(path, lengths_s):
    path.mkdir(parents=True, exist_ok=True)
    rows = ["global_step,iteration,charts/episodic_length_s"]
    rows += [f"{(i + 1) * STEP},{i + 1},{x}" for i, x in enumerate(lengths_s)]
    (path / "progress.csv").write_text("\n".join(rows) + "\n")


def stage4_run(folder, lengths_s, saturated=None, name="stage4.pt"):
    """A Stage 4 run folder as stage4_coadapt.py --keep-every 1 leaves it: progress.csv, the checkpoint, a kept
    copy per iteration and the index."""
    write_progress(folder, lengths_s)
    save = folder / name
    for i in range(len(lengths_s)):
        save.write_bytes(f"iteration {i + 1}".encode())
        keep_checkpoint(save, (i + 1) * STEP, (saturated or [0.0] * len(lengths_s))[i], threshold=0.2)
    return save


def test_picks_the_first_copy_whose_two_iteration_mean_reaches_the_target(tmp_path):
    write_progress(tmp_path / "s3", [15.0, 18.0, 16.0, 18.0])  # the last two: 17 s -> target 15.3 s
    save = stage4_run(tmp_path / "s4", [4.0, 8.0, 12.0, 16.0, 14.0, 17.0, 18.0])
    result = cp.pick_recovered(save, tmp_path / "s3")
    assert result["stage3_episode_s"] == pytest.approx(17.0)
    assert result["target_episode_s"] == pytest.approx(15.3)
    # iteration 4 alone reaches 16 s, but its mean with iteration 3 is 14; iterations 5+6 average 15.5
    assert result["global_step"] == 6 * STEP and result["reason"].startswith("first copy")
    assert result["checkpoint"].endswith(f"stage4_{6 * STEP}.pt")
    assert (tmp_path / "s4" / f"stage4_{6 * STEP}.pt").read_bytes() == b"iteration 6"
    # a window of 1 takes single iterations on both sides: Stage 3's last (18 s) x 0.85 = 15.3 s, met by iteration 4
    assert cp.pick_recovered(save, tmp_path / "s3", window=1, frac=0.85)["global_step"] == 4 * STEP


def test_a_saturated_exo_before_recovery_gives_the_authors_pick(tmp_path):
    write_progress(tmp_path / "s3", [17.0, 17.0])
    save = stage4_run(tmp_path / "s4", [4.0, 8.0, 12.0, 16.0, 17.0], saturated=[0.0, 0.1, 0.5, 0.6, 0.6])
    result = cp.pick_recovered(save, tmp_path / "s3")
    assert result["recovered_step"] == 5 * STEP
    assert result["global_step"] == 2 * STEP and "saturated" in result["reason"]


def test_the_controls_are_named_at_the_same_step_or_the_gap_is_an_error(tmp_path):
    write_progress(tmp_path / "s3", [10.0, 10.0])
    save = stage4_run(tmp_path / "smat", [4.0, 9.0, 10.0, 10.0])
    ctl = stage4_run(tmp_path / "f", [16.0, 16.0, 16.0, 16.0])
    short = stage4_run(tmp_path / "b", [16.0, 16.0])
    result = cp.pick_recovered(save, tmp_path / "s3", controls=[ctl])
    assert result["global_step"] == 3 * STEP
    assert result["controls"] == {str(ctl): str(tmp_path / "f" / f"stage4_{3 * STEP}.pt")}
    with pytest.raises(cp.PickError, match=r"--control .*b.*no copy at the pick's step 196,608"):
        cp.pick_recovered(save, tmp_path / "s3", controls=[ctl, short])


def test_a_human_that_never_recovers_is_an_error_naming_the_gap(tmp_path):
    write_progress(tmp_path / "s3", [17.0, 17.0])
    save = stage4_run(tmp_path / "s4", [4.0, 6.0, 9.0])
    with pytest.raises(cp.PickError, match=r"not recovered by step 196,608.*7.50 s.*15.30 s.*--resume"):
        cp.pick_recovered(save, tmp_path / "s3")


def test_bad_input_names_the_file(tmp_path):
    write_progress(tmp_path / "s3", [17.0, 17.0])
    with pytest.raises(cp.PickError, match="kept-copy index"):
        cp.pick_recovered(tmp_path / "nothing.pt", tmp_path / "s3")
    save = stage4_run(tmp_path / "s4", [4.0, 17.0, 17.0])
    with pytest.raises(cp.PickError, match="--stage3-run"):
        cp.pick_recovered(save, tmp_path / "missing_stage3")
    with pytest.raises(cp.PickError, match="--recovered-frac"):
        cp.pick_recovered(save, tmp_path / "s3", frac=0.0)
    (tmp_path / "s4" / f"stage4_{3 * STEP}.pt").unlink()
    with pytest.raises(cp.PickError, match="is missing"):
        cp.pick_recovered(save, tmp_path / "s3")


def test_the_cli_prints_the_pick_and_writes_it(tmp_path, capsys):
    write_progress(tmp_path / "s3", [17.0, 17.0])
    save = stage4_run(tmp_path / "s4", [4.0, 16.0, 17.0])
    out = tmp_path / "pick.json"
    assert ev.main(["pick", "--checkpoint", str(save), "--stage3-run", str(tmp_path / "s3"), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"picked {tmp_path / 's4' / f'stage4_{3 * STEP}.pt'} at 196,608 steps" in text
    assert json.loads(out.read_text())["global_step"] == 3 * STEP
    assert ev.main(["pick", "--checkpoint", str(save)]) == 2
    assert "--stage3-run" in capsys.readouterr().err
