"""Figures: the same figure written twice is the same bytes, SVG included."""

from services.metatest import figures


def _figure():
    plt = figures.pyplot()
    fig, ax = plt.subplots(figsize=(3, 2))
    figures.band(ax, [0, 1, 2], [0.1, 0.2, 0.3], [0.5, 0.6, 0.9], figures.color("groove"))
    figures.a2c_line(ax)
    ax.set_title(figures.label("optimal_regret"))
    return fig


def test_saving_the_same_figure_twice_gives_the_same_bytes(tmp_path):
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    first = figures.save(_figure(), tmp_path / "a" / "fig.png")
    second = figures.save(_figure(), tmp_path / "b" / "fig.png")
    assert [p.suffix for p in first] == [".png", ".svg"]
    for a, b in zip(first, second):
        assert a.read_bytes() == b.read_bytes(), a.name
    svg = first[1].read_text()
    assert "<dc:date>" not in svg and "Optimal regret" in svg
