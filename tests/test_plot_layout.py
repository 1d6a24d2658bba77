"""The snapshot figure of `jaxdem plot` (jaxdem.plot.snapshots_figure) fills its page
for tall and wide domains alike: four frames of a domain three times taller than wide
go side by side (stacked in an 8 x 12 in page, each panel would be 1 in wide, 7.5 % of
the page drawn). Reference: the panels' drawn area (axes after the
equal-aspect adjustment) as a fraction of the figure, measured 0.48-0.56 for tall,
square and wide domains; the bound 0.35 leaves room for font and layout differences."""
import numpy as np
import pytest

from jaxdem.plot import snapshots_figure


def fake_result(width, height, n=30, frames=4):
    """A result's frames and particles as jaxdem.results.load gives them: n grains in a
    side view width (x) by height (z) [m], at rest."""
    x0 = np.random.default_rng(0).uniform([0, 0, 0], [width, 0.01, height], (n, 3))
    pos = np.stack([x0] * frames)
    return {"frames": {"time": np.arange(frames) * 0.1, "position": pos, "displacement": pos - x0},
            "particles": {"radius": np.full(n, 0.002), "initial_position": x0}}


@pytest.mark.parametrize("width, height", [(0.1, 0.3), (0.1, 0.1), (0.3, 0.1)])
def test_snapshot_panels_fill_the_figure(width, height):
    import matplotlib.pyplot as plt
    fig = snapshots_figure(fake_result(width, height))
    fig.canvas.draw()
    panels = [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]
    drawn = sum(ax.get_position().width * ax.get_position().height for ax in panels)
    plt.close(fig)
    assert len(panels) == 4 and drawn > 0.35, drawn
