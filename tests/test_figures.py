"""Result figures: agents grouped by family, one panel per split."""

from __future__ import annotations

import cv2
import pytest

from mpa.evaluation.figures import agent_style, family, metric_bars, order_agents


def test_agents_are_told_apart_by_family_and_base():
    assert family("ltf") == ("base", "ltf")
    assert family("mpa:vad+no-q") == ("mpa", "vad")
    assert family("oracle:ltf") == ("oracle", "ltf")
    assert family("oracle-ahead:mpa:vad+route=0.25") == family("oracle-tail:mpa:vad") == ("oracle", "vad")
    assert family("bc-safe") == ("baseline", "")
    agents = ["oracle:ltf", "bc-safe", "mpa:vad", "ltf", "vad", "mpa:ltf", "diffusion", "mpa:ltf+no-q"]
    # each base beside its MPA agents, then the baselines in their order, then the reference
    assert order_agents(agents) == [
        "ltf",
        "mpa:ltf",
        "mpa:ltf+no-q",
        "vad",
        "mpa:vad",
        "bc-safe",
        "diffusion",
        "oracle:ltf",
    ]
    # a base and its MPA agent share a hue (light / dark); a variant sits between them
    base, mpa, variant = agent_style("ltf"), agent_style("mpa:ltf"), agent_style("mpa:ltf+no-q")
    assert (
        base["edgecolor"] == mpa["color"] == variant["edgecolor"]
        and len({base["color"], mpa["color"], variant["color"]}) == 3
    )
    assert (
        agent_style("oracle:ltf")["hatch"]
        and agent_style("bc-safe", 0)["color"] != agent_style("diffusion", 1)["color"]
    )


def test_metric_bars_draws_one_panel_per_split(tmp_path, monkeypatch):
    import warnings

    from matplotlib.figure import Figure

    drawn = []
    save = Figure.savefig
    monkeypatch.setattr(Figure, "savefig", lambda self, *a, **kw: (drawn.append(self), save(self, *a, **kw))[1])

    def entry(m):
        return {"hdscore": {"mean": m, "std": 2.0}}

    summary = {
        "ltf": {"unseen": entry(30.0), "safety_critical": entry(20.0)},
        "mpa:ltf": {"unseen": entry(70.0), "safety_critical": entry(55.0)},
        "bc-safe": {"unseen": entry(15.0)},
    }
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a layout matplotlib could not apply warns
        path = metric_bars(summary, ["bc-safe", "mpa:ltf", "ltf", "absent"], tmp_path / "f.png")
    img = cv2.imread(str(path))
    assert img is not None and img.shape[1] > img.shape[0] and img.std() > 10
    (fig,) = drawn
    panels = [ax for ax in fig.axes if ax.get_title()]
    assert [ax.get_title() for ax in panels] == ["unseen town", "safety-critical"]
    # the names once, left of the first panel; "absent" left out; the first agent on top
    assert [t.get_text() for t in panels[0].get_yticklabels()] == ["ltf", "mpa:ltf", "bc-safe"]
    for ax, want in zip(panels, ([30.0, 70.0, 15.0], [20.0, 55.0])):
        assert [round(b.get_width(), 6) for b in ax.patches] == want
        assert ax.get_ylim()[0] > ax.get_ylim()[1]
    assert "HDScore" in panels[0].get_xlabel() and "std over seeds" in panels[0].get_xlabel()
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert [x for x in legend if x] == ["base policies:", "ltf", "MPA:", "mpa:ltf", "baselines:", "bc-safe"]


@pytest.mark.parametrize("case", ["benchmark", "validation"])
def test_metric_bars_legend_and_long_names_fit_without_overlap(tmp_path, monkeypatch, case):
    """The benchmark's figure: 30 agents with names of up to 60 characters on three splits. The
    legend lies above every panel and its title, the names left of the first panel, and all of
    it inside the image (the old layout, three panels of vertical bars in a row, was 40 inches
    wide, and its legend covered the middle panel's title)."""
    from matplotlib.figure import Figure

    drawn = []
    save = Figure.savefig
    monkeypatch.setattr(Figure, "savefig", lambda self, *a, **kw: (drawn.append(self), save(self, *a, **kw))[1])
    long = "+paper+route=0.25+value=value-final+ensemble=3+pessimism=1"
    if case == "benchmark":  # every family, three splits
        agents = ["ltf", "vad", "ad-mlp", "bc-safe", "diffusion", "oracle:ltf"]
        agents += [f"mpa:{b}{long}{'+comfort' * i}" for b in ("ltf", "vad", "ad-mlp") for i in range(8)]
        splits = ("in_domain", "unseen", "safety_critical")
    else:  # the selection's candidates: MPA agents alone (a legend of one group), one split
        agents = [f"mpa:{b}{'+comfort' * i}" for b in ("ltf", "vad", "ad-mlp") for i in range(13)]
        splits = ("validation",)
    summary = {
        a: {s: {"hdscore": {"mean": 40.0 + i, "std": 1.0, "ci": [30.0, 50.0 + i]}} for s in splits}
        for i, a in enumerate(agents)
    }
    metric_bars(summary, agents, tmp_path / "f.png")
    (fig,) = drawn
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig).draw()  # laid out again as it was saved (the saving closed its canvas)
    renderer = fig.canvas.get_renderer()
    width, height = fig.canvas.get_width_height()
    assert width < 2000, "the figure is as wide as one split's panel, not the sum of three"
    legend = fig.legends[0].get_window_extent(renderer)
    panels = [ax for ax in fig.axes if ax.get_title()]
    assert len(panels) == len(splits)
    for ax in panels:
        assert legend.y0 >= ax.title.get_window_extent(renderer).y1, "the legend covers a panel's title"
        assert legend.y0 >= ax.get_window_extent(renderer).y1
    names = [t.get_window_extent(renderer) for t in panels[0].get_yticklabels()]
    for box in [legend, *names]:
        assert box.x0 >= 0 and box.y0 >= 0 and box.x1 <= width and box.y1 <= height, "drawn outside the image"
    assert max(b.x1 for b in names) <= panels[0].get_window_extent(renderer).x0 + 1


def test_metric_bars_marks_rows_on_fewer_scenes(tmp_path, monkeypatch):
    """A row that a running benchmark has driven on 3 of a split's 30 scenes is drawn faded and
    says so beside its value; rows on every scene are drawn as usual; where every row is on the
    same scenes nothing is marked."""
    from matplotlib.figure import Figure

    from mpa.evaluation.figures import PARTIAL_ALPHA

    drawn = []
    save = Figure.savefig
    monkeypatch.setattr(Figure, "savefig", lambda self, *a, **kw: (drawn.append(self), save(self, *a, **kw))[1])

    def entry(m, scenes):
        return {"hdscore": {"mean": m, "std": 1.0, "ci": [m - 5, m + 5]}, "scenes": scenes}

    summary = {
        "ltf": {"unseen": entry(22.0, 30), "in_domain": entry(70.0, 20)},
        "mpa:ltf": {"unseen": entry(42.0, 30), "in_domain": entry(77.0, 20)},
        "mpa:ltf+value2=x": {"unseen": entry(38.0, 3), "in_domain": entry(95.0, 20)},
    }
    metric_bars(summary, list(summary), tmp_path / "f.png")
    (fig,) = drawn
    panels = {ax.get_title(): ax for ax in fig.axes if ax.get_title()}
    unseen, in_domain = panels["unseen town"], panels["in-domain"]
    assert [b.get_alpha() for b in unseen.patches] == [None, None, PARTIAL_ALPHA]
    assert [t.get_text() for t in unseen.texts] == ["22", "42", "38 (3/30)"]
    assert [b.get_alpha() for b in in_domain.patches] == [None, None, None]
    assert [t.get_text() for t in in_domain.texts] == ["70", "77", "95"]
    assert "faded" in fig.get_supxlabel()
