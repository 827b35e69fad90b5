"""The simulation figures as drawn (issue 18): each title fits inside its figure, and the legend sits outside
every panel, so it covers no curve. Measured on the rendered figure (Agg), for walking rollouts (cycle
averages) and falling ones (time series, the longer key to the line styles)."""

import pytest

import evaluate
from test_evaluate_sim import _figure_runs, falling_run, synthetic_run

RUNS = {"walking": lambda: synthetic_run(cycles=8), "falling": lambda: falling_run((12, 20, 9, 30))}


def _overlap(a, b):
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


@pytest.mark.parametrize("kind", RUNS)
def test_titles_fit_and_legends_cover_no_panel(kind):
    figs = evaluate.sim_figures(_figure_runs(RUNS[kind]()))
    assert set(figs) == {"fig2_kinematics", "fig3_stage4_profiles", "fig4_hip_muscles"}
    for name, fig in figs.items():
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        page = fig.bbox
        title = fig._suptitle.get_window_extent(renderer)
        assert page.x0 <= title.x0 and title.x1 <= page.x1 and title.y1 <= page.y1, (name, title, page)
        axes = fig.get_axes()
        assert all(ax.get_legend() is None for ax in axes), name  # no legend inside a panel
        assert len(fig.legends) == 1, name
        legend = fig.legends[0].get_window_extent(renderer)
        assert page.x0 <= legend.x0 and legend.x1 <= page.x1 and page.y0 <= legend.y0, (name, legend)
        for ax in axes:
            assert not _overlap(legend, ax.get_window_extent(renderer)), (name, ax.get_title())
        # every curve drawn in a panel is named once in the legend
        labels = [t.get_text() for t in fig.legends[0].get_texts()]
        drawn = {ln.get_label() for ax in axes for ln in ax.get_lines() if not ln.get_label().startswith("_")}
        assert sorted(labels) == sorted(drawn), name
