"""`evaluate.py trial` on dry-run logs: every output says the numbers come from simulated motors and a scripted
wearer (title, table headings, summary line, figure, JSON) and none sets the paper's Table IV beside them;
device logs keep the paper's columns; dry runs and device logs are never pooled."""

import json

import pytest

import evaluate as ev
from test_evaluate_cli import write_log
from test_evaluate_trial_filter import write_deploy_log

# the paper's Table IV means, its S1 at 10 N·m as a table cell, Lim et al. 2019's MPP range, the paper's 13.6 W
PAPER_NUMBERS = ("13.6 ± 2.5", "23.8 ± 4.3", "| 6.12 |", "9.9–11.6", "13.6 W")


def run(capsys, logs, out):
    assert ev.main(["trial", "--logs-dir", str(logs), "--out-dir", str(out), "--min-cycles", "3"]) == 0
    return (out / "trial_table.md").read_text(), json.loads((out / "trial_metrics.json").read_text()), \
        capsys.readouterr().out


def test_dry_run_logs_are_labelled_everywhere_and_not_set_beside_the_paper(tmp_path, capsys):
    logs = tmp_path / "LOGS"
    write_deploy_log(logs / "S1" / "10Nm.csv", seconds=20.0, source="dry-run")
    write_deploy_log(logs / "S1" / "15Nm.csv", seconds=20.0, seed=1, source="dry-run")
    md, numbers, printed = run(capsys, logs, tmp_path / "out")

    title = md.splitlines()[0]
    assert title.startswith("# Dry run, not a hardware trial")
    headings = [ln for ln in md.splitlines() if ln.startswith("## ")]
    assert len(headings) == 2 and all(h.startswith("## Dry run: ") and "simulated motors" in h for h in headings)
    summary = [ln for ln in md.splitlines() if " W at τ_RMS " in ln]  # the summary lines: MPP at τ_RMS
    assert len(summary) == 2
    assert all(ln.startswith("**Dry run (simulated motors, scripted wearer), ") and "not a hardware result" in ln
               for ln in summary)
    assert not any(p in md for p in PAPER_NUMBERS)
    # the paper is named only to say that it is not compared
    assert [ln for ln in md.splitlines() if "Table IV" in ln or "Lim et al." in ln] == [
        ln for ln in md.splitlines() if "are not set beside them" in ln]
    table_header = [ln for ln in md.splitlines() if ln.startswith("| Subject")][0]
    assert "paper" not in table_header and "(scripted)" in table_header
    assert "Hardware" not in md

    assert numbers["source"] == "dry-run" and numbers["paper"] is None
    assert printed.rstrip().splitlines()[-1] == ("trial: these logs are a dry run (simulated motors, scripted "
                                                 "wearer): a check of the pipeline, not hardware results")

    fig = ev.trial_figure(ev.analyse_trials(ev.discover_logs(logs, []), ev.TrialArgs()))
    suptitle = fig._suptitle.get_text()
    assert suptitle.startswith("Dry run (simulated motors, scripted wearer): not a hardware trial")
    assert "Hardware" not in suptitle
    assert all("dry run" in t.get_text() for t in fig.get_axes()[0].get_legend().get_texts())


def test_device_logs_keep_the_paper_columns(tmp_path, capsys):
    logs = tmp_path / "LOGS"
    write_deploy_log(logs / "S1" / "10Nm.csv", seconds=20.0, source="device")
    md, numbers, printed = run(capsys, logs, tmp_path / "out")
    assert md.startswith("# Hardware trials") and "13.6 ± 2.5" in md and "| 6.12 |" in md
    assert "Here (10 N·m): MPP" in md and "Lim et al. 2019" in md
    assert "Dry run" not in md and "dry run" not in printed
    assert numbers["source"] == "device" and numbers["paper"]["table_iv_mean"]["10"]["mpp"] == [13.6, 2.5]
    assert numbers["source_not_recorded"] == []


def test_logs_without_a_source_column_are_taken_as_the_device_and_say_so(tmp_path, capsys):
    logs = tmp_path / "LOGS"
    write_log(logs / "S1" / "10Nm.csv", 10)  # a log from before deploy_exo.py recorded its source
    md, numbers, _ = run(capsys, logs, tmp_path / "out")
    assert md.startswith("# Hardware trials") and "1 log(s) do not record their source" in md
    assert numbers["source"] == "device" and numbers["source_not_recorded"] == [str(logs / "S1" / "10Nm.csv")]


def test_dry_runs_and_device_logs_are_not_pooled(tmp_path, capsys):
    logs = tmp_path / "LOGS"
    dry = write_deploy_log(logs / "S1" / "10Nm.csv", seconds=20.0, source="dry-run")
    write_deploy_log(logs / "S2" / "10Nm.csv", seconds=20.0, source="device")
    with pytest.raises(ev.EvaluationError, match="analyse dry runs and hardware trials separately"):
        ev.run_trial(ev.TrialArgs(logs_dir=logs, out_dir=tmp_path / "out"))
    assert ev.main(["trial", "--logs-dir", str(logs), "--out-dir", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and str(dry) in err and "Traceback" not in err
    assert not (tmp_path / "out" / "trial_table.md").exists()


def test_a_log_naming_two_sources_is_refused(tmp_path):
    path = write_deploy_log(tmp_path / "10Nm.csv", seconds=20.0, source="dry-run")
    lines = path.read_text().splitlines()
    lines[-1] = lines[-1].rsplit(",", 1)[0] + ",device"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ev.EvaluationError, match="names more than one source"):
        ev.analyse_log(path, 10.0, ev.TrialArgs())
