"""The recovered rule (smat/checkpoint_pick.py, `evaluate.py pick`): which kept Stage 4 copy, from the run's own
training curve, with the authors' saturation rule on top and the controls at the same step."""

import json
import re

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


def stage4_run(folder, lengths_s, saturated=None, name="stage4.pt", keep_every=1):
    """A Stage 4 run folder as stage4_coadapt.py --keep-every K leaves it: progress.csv, the checkpoint, a kept
    copy every K iterations and at the last, and the index."""
    write_progress(folder, lengths_s)
    save = folder / name
    for i in range(len(lengths_s)):
        save.write_bytes(f"iteration {i + 1}".encode())
        if (i + 1) % keep_every == 0 or i + 1 == len(lengths_s):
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
    with pytest.raises(cp.PickError, match=re.escape(f"--control {short}: ") + r".*no copy at the pick's step "
                       r"196,608 \(it stops before it; continue it with --resume\)"):
        cp.pick_recovered(save, tmp_path / "s3", controls=[ctl, short])
    sparse = stage4_run(tmp_path / "b5", [16.0] * 4, keep_every=2)  # copies at 2 and 4, none at 3
    with pytest.raises(cp.PickError, match=r"it kept no copy there"):
        cp.pick_recovered(save, tmp_path / "s3", controls=[sparse])


def test_with_sparse_copies_the_pick_is_the_first_copy_after_the_recovered_iteration(tmp_path):
    """--keep-every 5 (the default): the human recovers at iteration 7, the copies are at 5, 10 and 15, and
    iteration 10's own window dips below the target; the pick is still the copy at 10, the first kept after."""
    write_progress(tmp_path / "s3", [17.0, 17.0])
    lengths = [4, 5, 6, 8, 10, 14, 17, 17, 15, 14, 16, 17, 17, 17, 17]
    save = stage4_run(tmp_path / "s4", lengths, keep_every=5)
    result = cp.pick_recovered(save, tmp_path / "s3")
    assert result["recovered_step"] == 7 * STEP  # (14 + 17) / 2 = 15.5 >= 0.9 x 17; iteration 10: 14.5
    assert result["global_step"] == 10 * STEP
    # a run that recovered after its last kept copy says so
    short = stage4_run(tmp_path / "s4b", lengths[:9], keep_every=5)  # copies at 5 and 9 (the last iteration)
    assert cp.pick_recovered(short, tmp_path / "s3")["global_step"] == 9 * STEP
    write_progress(tmp_path / "s4b", lengths[:12])  # the run went on past its last copy (stopped between copies)
    index = json.loads((tmp_path / "s4b" / "stage4_kept.json").read_text())
    index["kept"] = [k for k in index["kept"] if k["global_step"] <= 5 * STEP]
    index["last_unsaturated"] = index["kept"][-1]["path"]
    (tmp_path / "s4b" / "stage4_kept.json").write_text(json.dumps(index))
    with pytest.raises(cp.PickError, match=r"recovered at step 458,752, after the last kept copy \(327,680\)"):
        cp.pick_recovered(short, tmp_path / "s3")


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
    with pytest.raises(cp.PickError, match=r"no row for 1 of the 3 kept steps \(first \[196608\]\): not this "
                       r"checkpoint's run"):
        cp.pick_recovered(save, tmp_path / "s3", run=tmp_path / "s3")  # another run's progress.csv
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
