"""What a fidelity arm changes in training: the buffer's and the lifetimes' series, per run.

    python experiments/buffer_dynamics.py --campaign groove=$CONFIRM --campaign groove_cap160=$FIDELITY \
        --seeds 3-5 --from-step 400 \
        --out docs/results/groove_vs_lpg/fidelity/buffer_dynamics.json

``$CONFIRM`` and ``$FIDELITY`` are the folders those campaigns ran in. Each is laid out as a campaign's (``mlflow.db`` beside ``runs/``;
each ``runs/<arm>-<seed>/trained.json`` names its MLflow run). The MLflow stores are not
committed, so this reads them where the campaign ran and writes what it found to ``--out``.
Per run and series: the mean over the logged steps from ``--from-step`` on (the buffer at
capacity 160 is full from about step 400), and the last value. Series:

- ``buffer/size``, ``buffer/mean_score`` (the stored levels' mean score, here regret
  against the antagonist), ``buffer/replay_effective_levels`` (1/Σp² of the replay
  distribution), ``buffer/replay_fraction`` (share of hand-outs that were replays);
- ``lifetime/regret`` and ``lifetime/score`` of the lifetimes that ended (steps where none
  ended are not logged), ``lifetime/a2c_normalized_return``;
- ``validation/gridworld_iqm`` (every 200 steps, so its mean covers few points).
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np


def parse_seeds(text: str) -> tuple[int, ...]:
    """``3-5`` -> (3, 4, 5); ``4`` -> (4,)."""
    lo, _, hi = text.partition("-")
    return tuple(range(int(lo), int(hi or lo) + 1))


SERIES = ("buffer/size", "buffer/mean_score", "buffer/replay_effective_levels", "buffer/replay_fraction",
          "lifetime/regret", "lifetime/score", "lifetime/a2c_normalized_return", "validation/gridworld_iqm")


def run_series(client, run_id: str, from_step: int) -> dict:
    out = {}
    for key in SERIES:
        points = sorted((m.step, m.value) for m in client.get_metric_history(run_id, key))
        late = [v for s, v in points if s >= from_step and np.isfinite(v)]
        out[key] = {"mean_from_step": float(np.mean(late)) if late else None, "points": len(late),
                    "last": points[-1][1] if points else None}
    return out


def parse_campaign(text: str) -> tuple[str, pathlib.Path]:
    arm, sep, path = text.partition("=")
    if not sep or not (pathlib.Path(path) / "mlflow.db").is_file():
        raise argparse.ArgumentTypeError(f"{text!r}: expected ARM=DIR with DIR/mlflow.db")
    return arm, pathlib.Path(path)


def main(argv=None) -> None:
    from mlflow import MlflowClient

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--campaign", action="append", required=True, type=parse_campaign, help="ARM=DIR (repeatable)")
    p.add_argument("--seeds", default="3-5", type=parse_seeds)
    p.add_argument("--from-step", type=int, default=400)
    p.add_argument("--out", required=True, type=pathlib.Path)
    args = p.parse_args(argv)
    report = {"from_step": args.from_step, "arms": {}}
    for arm, root in args.campaign:
        client = MlflowClient(f"sqlite:///{root.resolve() / 'mlflow.db'}")
        runs = {}
        for seed in args.seeds:
            record = root / "runs" / f"{arm}-{seed}" / "trained.json"
            if record.exists():
                runs[seed] = run_series(client, json.loads(record.read_text())["run_id"], args.from_step)
        means = {key: float(np.mean([r[key]["mean_from_step"] for r in runs.values()
                                     if r[key]["mean_from_step"] is not None]))
                 for key in SERIES if any(r[key]["mean_from_step"] is not None for r in runs.values())}
        report["arms"][arm] = {"runs": runs, "mean_over_runs": means}
        print(json.dumps({"arm": arm, "seeds": sorted(runs), **{k: round(v, 4) for k, v in means.items()}}))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
