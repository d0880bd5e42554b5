"""The figures of a suite result."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from services.metatest import figures
from services.metatest.baseline_cache import as_array

CURVES_SHOWN = 16  # learning curves on the curves figure's page


def write_plots(result: dict, directory: str | Path) -> list[Path]:
    """curves (mean learning curve per environment), scores (the distribution of
    per-environment scores, with the 75 % line) and, when there is one, profile; each as
    PNG (150 dpi) and SVG."""
    plt = figures.pyplot()
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    suite, method = result["suite"], figures.label(result["method"])
    out = []

    total = len(result["envs"])
    names = list(result["envs"])[:CURVES_SHOWN]  # a readable page; the JSON holds every curve
    cols = min(4, len(names))
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.4 * rows), squeeze=False)
    for i, (ax, name) in enumerate(zip(axes.ravel(), names)):
        e = result["envs"][name]
        ax.plot(e["curve_updates"], as_array(e["curve"]), marker=".", label=method)
        # The references at the same budget: A2C's final return, and the DP optimum.
        if e.get("a2c_return") is not None and math.isfinite(e["a2c_return"]):
            ax.axhline(e["a2c_return"], color="k", ls=":", lw=1, label="A2C (final)")
        if e.get("optimal_return") is not None:
            ax.axhline(e["optimal_return"], color="tab:green", ls="--", lw=1, label="optimum (DP)")
        ax.set_title(name, fontsize=9)
        ax.tick_params(labelsize=7)
        if i % cols == 0:
            ax.set_ylabel("episode return", fontsize=8)
        if i >= len(names) - cols:
            ax.set_xlabel("agent updates", fontsize=8)
        if i == 0:
            ax.legend(fontsize=6)
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    shown = f"the first {len(names)} of {total} environments (all in the JSON)" if total > len(names) else \
        f"{total} environments"
    fig.suptitle(f"{suite}: training-episode return vs agent updates ({method}), {shown}", fontsize=10)
    out += figures.save(fig, directory / f"{suite}_curves.png")

    means = {n: float(np.mean(as_array(e["normalized"]))) for n, e in result["envs"].items()}
    finite = {n: m for n, m in means.items() if math.isfinite(m)}
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.4))
    vals = np.array(sorted(finite.values()))
    if vals.size:
        a1.hist(vals, bins=min(30, max(5, vals.size // 2)), color="tab:blue", alpha=0.8)
        a2.bar(np.arange(vals.size), vals, color=np.where(vals < 0.75, "tab:red", "tab:blue"))
    a1.axvline(0.75, color="k", ls="--", lw=1, label="75% of A2C")
    a2.axhline(0.75, color="k", ls="--", lw=1, label="75% of A2C")
    figures.a2c_line(a1, horizontal=False)
    figures.a2c_line(a2)
    a2.legend(fontsize=7, loc="upper left")
    a1.set_xlabel("score (mean over seeds)")
    a1.set_ylabel("environments")
    a2.set_xlabel("environments, sorted")
    a2.set_ylabel("score")
    title = f"{suite} score distribution ({method})"
    if "fraction_below_75" in result and result["fraction_below_75"]["fraction"] is not None:
        title += f": {result['fraction_below_75']['fraction']:.0%} of levels under 75% of A2C"
    fig.suptitle(title, fontsize=10)
    out += figures.save(fig, directory / f"{suite}_scores.png")

    prof = result.get("performance_profile")
    if prof:
        fig, ax = plt.subplots(figsize=(4.5, 3.2))
        taus, p, ci = np.array(prof["taus"]), as_array(prof["profile"]), np.array(prof["ci"], np.float64)
        ax.plot(taus, p, color="tab:blue")
        figures.band(ax, taus, ci[0], ci[1], "tab:blue")
        ax.set_xlabel("score τ")
        ax.set_ylabel("fraction of runs > τ")
        ax.set_title(f"{suite} performance profile ({method})", fontsize=10)
        out += figures.save(fig, directory / f"{suite}_profile.png")
    return out

