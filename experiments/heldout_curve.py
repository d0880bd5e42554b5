"""Held-out learning curves: meta-test η snapshots of CPU runs on the fixed held-out set.

Every snapshot (``eta_000100.pkl``, …) of every run is evaluated exactly as
`cpu_learning.py` evaluates its final η: the same held-out levels, agent seeds and A2C
baseline (trained once, it does not depend on η), so points compare across runs.

    python experiments/heldout_curve.py out/ar out/uniform --steps 0,200,400,600,800 \
        --json out/heldout_curve.json --png out/heldout_curve.png
    python experiments/heldout_curve.py out/uniform --steps 900,1000 --merge out/heldout_curve.json \
        --json docs/results/heldout_curve.json --png docs/results/heldout_curve.png
"""

from __future__ import annotations

import argparse
import json
import pathlib
import pickle
import sys

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from cpu_learning import cpu_config  # noqa: E402

from groove_core.evaluation import heldout  # noqa: E402
from groove_core.metatrain import MetaTrainer  # noqa: E402
from groove_core.lpg.network import init_lpg  # noqa: E402


def main():
    p = argparse.ArgumentParser()
    p.add_argument("runs", nargs="+")
    p.add_argument("--steps", default="0,200,400,600,800")
    p.add_argument("--heldout-levels", type=int, default=32)
    p.add_argument("--agent-seeds", type=int, default=4)
    p.add_argument("--json", required=True)
    p.add_argument("--png", required=True)
    p.add_argument("--merge", nargs="*", default=[], help="earlier --json outputs to include in the plot")
    args = p.parse_args()
    steps = [int(s) for s in args.steps.split(",")]
    results, a2c = [], None
    for run in map(pathlib.Path, args.runs):
        summary = json.loads((run / "summary.json").read_text())
        cfg = cpu_config(summary["score"], summary["config"]["seed"])
        trainer = MetaTrainer(cfg)
        levels = heldout.heldout_levels(args.heldout_levels, seed=summary["heldout"]["level_seed"], dist=cfg.levels)
        max_updates = trainer.max_lifetime
        for step in steps:
            if step == 0:
                # The same initial η the run started from (its seed's first split).
                eta = init_lpg(jax.random.split(jax.random.PRNGKey(cfg.seed), 5)[0], cfg.lpg)
            else:
                path = run / f"eta_{step:06d}.pkl"
                if not path.exists():
                    continue
                eta = pickle.loads(path.read_bytes())
            res = heldout.evaluate(cfg.lpg, eta, levels, args.agent_seeds, seed=7, max_updates=max_updates,
                                   a2c_returns=a2c, env=trainer.env, num_envs=cfg.meta.num_envs)
            a2c = res["a2c_returns"]
            row = {"run": str(run), "score": summary["score"], "meta_step": step, **res["aggregate"]}
            results.append(row)
            print(json.dumps(row), flush=True)
    for earlier in args.merge:
        results = json.loads(pathlib.Path(earlier).read_text()) + results
    pathlib.Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(args.json).write_text(json.dumps(results, indent=1))
    plot(results, args.png, f"Held-out Grid-Worlds: {args.heldout_levels} levels × {args.agent_seeds} seeds, 95% CI")


def plot(results: list[dict], png: str, title: str) -> None:
    """IQM with its CI band against the snapshot's meta-step, one line per score."""
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for score in dict.fromkeys(r["score"] for r in results):
        rows = sorted((r for r in results if r["score"] == score), key=lambda r: r["meta_step"])
        x = [r["meta_step"] for r in rows]
        ax.plot(x, [r["iqm"] for r in rows], marker="o", label=f"{score} (IQM)")
        ax.fill_between(x, [r["iqm_ci"][0] for r in rows], [r["iqm_ci"][1] for r in rows], alpha=0.25)
    ax.axhline(0, color="grey", lw=0.8, ls="--")
    ax.axhline(1, color="grey", lw=0.8, ls=":")
    ax.set(xlabel="meta-step of η", ylabel="A2C-normalised return (held-out)", title=title)
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png, dpi=110)


if __name__ == "__main__":
    main()
