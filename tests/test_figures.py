"""Figures a reviewer would accept: integer N ticks, readable seconds, legend beside the data, SE bands."""

from importlib.util import find_spec
from types import SimpleNamespace

import pytest
import torch

from torchpref import reproduce
from torchpref.reproduce import Curve, TaskSpec, method_style, plot_curves, plot_title

# found, not imported: every xdist worker collects every file, and matplotlib takes 0.3 CPU s
pytestmark = pytest.mark.skipif(find_spec("matplotlib") is None, reason="the figures need matplotlib")


def _curves(labels=("greedy", "dpp_ig"), seeds=2, batch=1, n=10):
    out = []
    for k, label in enumerate(labels):
        for s in range(seeds):
            qs = list(range(batch, n + 1, batch))
            align = [0.1 * i / n + 0.01 * s + k for i in qs]
            seconds = [0.05 * i * (k + 1) for i in qs]
            out.append(Curve(label, s, qs, align, [None] * len(qs), seconds))
    return out


@pytest.fixture
def figures(monkeypatch):
    import matplotlib.pyplot as plt  # here, not at collection (every xdist worker collects every file)

    kept = []
    monkeypatch.setattr(plt, "close", lambda fig=None: kept.append(fig))
    return kept


def _labels(ticks):
    return [t.get_text() for t in ticks if t.get_text()]


def test_n_ticks_are_integers_and_the_legend_is_beside_the_axes(tmp_path, figures):
    plot_curves(_curves(n=10), tmp_path / "n.png", x="queries")
    ax = figures[-1].axes[0]
    figures[-1].canvas.draw()
    ticks = [t for t in ax.get_xticks() if ax.get_xlim()[0] <= t <= ax.get_xlim()[1]]
    assert ticks and all(float(t).is_integer() for t in ticks), ticks
    legend = ax.get_legend()
    renderer = figures[-1].canvas.get_renderer()
    assert legend.get_window_extent(renderer).x0 >= ax.get_window_extent(renderer).x1  # not over the data
    assert "standard error" in legend.get_title().get_text()
    assert all(t.get_text().endswith("(2 seeds)") for t in legend.get_texts())


def test_one_seed_is_singular(tmp_path, figures):
    plot_curves(_curves(seeds=1), tmp_path / "one.png")
    texts = [t.get_text() for t in figures[-1].axes[0].get_legend().get_texts()]
    assert texts == ["greedy (1 seed)", "dpp_ig (1 seed)"]


def test_the_seconds_axis_is_logarithmic_with_plain_numbers(tmp_path, figures):
    plot_curves(_curves(n=200, batch=10), tmp_path / "s.png", x="seconds")
    ax = figures[-1].axes[0]
    figures[-1].canvas.draw()
    assert ax.get_xscale() == "log"
    labels = _labels(ax.get_xticklabels())
    assert labels and "0" not in labels and not any("^" in t for t in labels), labels
    assert {"1", "10"} <= set(labels), labels


def test_a_method_has_one_colour_in_every_figure(tmp_path, figures):
    plot_curves(_curves(labels=("greedy",)), tmp_path / "a.png")
    plot_curves(_curves(labels=("random", "medoids", "greedy (volume_removal)")), tmp_path / "b.png")
    alone = figures[-2].axes[0].get_lines()[0].get_color()
    among = {line.get_label(): line.get_color() for line in figures[-1].axes[0].get_lines()}
    assert among["greedy (volume_removal) (2 seeds)"] == alone == method_style("greedy")[0]
    assert method_style("dpp_ig") != method_style("dpp")  # one method's objectives stay apart


def test_titles_say_what_ran():
    assert plot_title(TaskSpec(name="lds", pool_size=300), "queries") == "lds: alignment against N (K = 300)"
    assert "against seconds" in plot_title(TaskSpec(name="lds", pool_size=50_000), "seconds")
    assert "K = 50 000" in plot_title(TaskSpec(name="lds", pool_size=50_000), "queries")


def test_the_ranking_skips_the_first_batch_and_names_a_method_that_stops_early():
    groups = reproduce.by_label(
        _curves(labels=("greedy", "dpp"), batch=10, n=20) + _curves(labels=("nonbatch",), n=10)
    )
    used, left_out = reproduce.ranked_checkpoints(groups, [10, 20])
    assert used == [20] and left_out == ["nonbatch"]
    groups = reproduce.by_label(_curves(labels=("greedy", "dpp"), batch=10, n=30))
    assert reproduce.ranked_checkpoints(groups, [10, 20, 30]) == ([20, 30], [])


def test_the_cosine_heatmap_title_spans_the_colour_bar(tmp_path, monkeypatch, figures):
    from torchpref.study import report

    w = torch.nn.functional.normalize(torch.randn(3, 3, generator=torch.Generator().manual_seed(0)), dim=1)
    results = [SimpleNamespace(w_hat=w[i], label=f"p{i}") for i in range(3)]
    report._cosine_figure(results, tmp_path / "cos.png")
    fig = figures[-1]
    assert fig._suptitle is not None and "cosine similarity" in fig._suptitle.get_text()
    assert all(not ax.get_title() for ax in fig.axes)
