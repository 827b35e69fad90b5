"""evaluate.write_outputs, the one ending of the table jobs (sim, ablation, trial, dataset): what it writes,
what it prints and in which order, what it returns."""

import json

import numpy as np

import evaluate as ev


def test_write_outputs_writes_then_prints_warnings_table_wrote_line_and_notes(tmp_path, capsys):
    fig, axes = ev.new_figure(1, 1, size_in=(2.0, 1.5))
    axes[0, 0].plot([0, 1], [0, 1])
    table = "# Job\n\n| a | b |\n|:---|---:|\n| x | 1.00 |\n"
    out_dir = tmp_path / "out"
    paths = ev.write_outputs(out_dir, "job", {"value": np.float64(1.5), "nan": float("nan")}, table,
                             {"figA": fig}, warnings=["w1", "w2"], notes=["note one", "note two"])

    want = {"json": out_dir / "job_metrics.json", "markdown": out_dir / "job_table.md",
            "figA": out_dir / "job_figA.png"}
    assert paths == {k: str(v) for k, v in want.items()}
    assert json.loads(want["json"].read_text()) == {"value": 1.5, "nan": None}
    assert want["markdown"].read_text() == table
    assert want["figA"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in out_dir.iterdir()) == sorted(p.name for p in want.values())  # no tmp files left

    printed = capsys.readouterr()
    assert printed.err == "warning: w1\nwarning: w2\n"
    wrote = "wrote " + ", ".join(str(p) for p in want.values())
    assert printed.out == f"{table}\n{wrote}\nnote one\nnote two\n"


def test_write_outputs_without_warnings_or_notes_prints_the_table_and_the_wrote_line(tmp_path, capsys):
    paths = ev.write_outputs(tmp_path, "t", {}, "table\n", {})
    assert list(paths) == ["json", "markdown"]
    printed = capsys.readouterr()
    assert printed.err == ""
    assert printed.out == f"table\n\nwrote {tmp_path / 't_metrics.json'}, {tmp_path / 't_table.md'}\n"
