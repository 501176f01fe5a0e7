"""Result figures: agents grouped by family, one panel per split."""

from __future__ import annotations

import cv2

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
    path = metric_bars(summary, ["bc-safe", "mpa:ltf", "ltf", "absent"], tmp_path / "f.png")
    img = cv2.imread(str(path))
    assert img is not None and img.shape[1] > img.shape[0] and img.std() > 10
    (fig,) = drawn
    panels = [ax for ax in fig.axes if ax.get_title()]
    assert [ax.get_title() for ax in panels] == ["unseen town", "safety-critical"]
    for ax, want in zip(panels, ([30.0, 70.0, 15.0], [20.0, 55.0])):
        assert [t.get_text() for t in ax.get_xticklabels()] == ["ltf", "mpa:ltf", "bc-safe"]  # "absent" left out
        assert [round(b.get_height(), 6) for b in ax.patches] == want
    assert "HDScore" in panels[0].get_ylabel() and "std over seeds" in panels[0].get_ylabel()
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert [x for x in legend if x] == ["base policies:", "ltf", "MPA:", "mpa:ltf", "baselines:", "bc-safe"]
