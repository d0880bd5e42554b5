"""What every figure groove writes shares: the paper's names for the methods, CI bands
that show, the A2C = 1 reference, and output as SVG and as a 150-dpi PNG.

Files keep the JSON's machine names (``groove``, ``optimal_regret``); only what a reader
sees on a figure uses the paper's (GROOVE, Optimal regret).
"""

from __future__ import annotations

from pathlib import Path

DPI = 150
LABELS = {"groove": "GROOVE", "lpg": "LPG", "pvl": "PVL", "l1": "L1", "optimal_regret": "Optimal regret",
          "untrained": "Untrained", "a2c": "A2C", "ppo": "PPO"}
# Fixed colours per method, so a method looks the same on every figure.
COLORS = {"groove": "tab:red", "lpg": "tab:blue", "pvl": "tab:green", "l1": "tab:purple",
          "optimal_regret": "tab:orange", "untrained": "tab:gray"}


def pyplot():
    """matplotlib.pyplot on the file-only backend (no display on a server)."""
    # Imported here: the backend must be chosen before pyplot loads, and pyplot costs ~1 s.
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def label(method: str) -> str:
    return LABELS.get(method, method)


def color(method: str, i: int = 0) -> str:
    return COLORS.get(method, f"C{i % 10}")


def band(ax, x, low, high, color: str, alpha: float = 0.25) -> None:
    """A 95 % CI band: filled, with its edges drawn, so it shows in print and on screen."""
    ax.fill_between(x, low, high, color=color, alpha=alpha, linewidth=0)
    ax.plot(x, low, color=color, lw=0.6, alpha=0.7)
    ax.plot(x, high, color=color, lw=0.6, alpha=0.7)


def a2c_line(ax, horizontal: bool = True) -> None:
    """The A2C-normalised reference: a score of 1 is A2C's return at the same budget."""
    line = ax.axhline if horizontal else ax.axvline
    line(1.0, color="k", ls=":", lw=1, label="A2C = 1")


def save(fig, path: str | Path) -> list[Path]:
    """Lay ``fig`` out and write it as ``path`` (PNG, 150 dpi) and beside it as SVG; close it.
    Returns both paths, PNG first."""
    plt = pyplot()
    path = Path(path).with_suffix(".png")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    # No date, and clip-path ids from a fixed salt: the same figure gives the same bytes,
    # so a committed SVG changes only when what it shows does.
    with plt.rc_context({"svg.hashsalt": "groove"}):
        fig.savefig(path.with_suffix(".svg"), metadata={"Date": None})
    plt.close(fig)
    return [path, path.with_suffix(".svg")]
