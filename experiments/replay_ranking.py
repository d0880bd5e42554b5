"""Where the replay ranks its levels: among all stored levels (today) or among the eligible ones only.

    PYTHONPATH=$TRAIN_TREE python experiments/replay_ranking.py \
        --runs $CONFIRM/runs --out docs/results/replay_ranking.json   # $TRAIN_TREE: a worktree of e360fff

A replay may draw only stored levels that no current lifetime holds (`LevelSampler.eligible`).
Today the buffer ranks and mixes over *every* stored level, P = (1 − ρ)·P_S + ρ·P_C, then
drops the levels in flight and renormalises (`LevelSampler.replay_distribution`). The other
order ranks the eligible levels among themselves, P_S and P_C both over them, then mixes.
This reads the buffers that real runs checkpointed (the confirmation campaign's GROOVE runs,
`cpu` preset, 16 lifetimes, capacity 500) and computes both distributions with the sampler's
own code, for β (the rank temperature) 0.1, PLR's, and 1, the runs' own. Figures per buffer:

- ``top``: the replay probability of the most likely level;
- ``effective_levels``: 1/Σp²;
- ``staleness_share``: the part of the replay mass that the staleness term ρ·P_C gives
  (ρ = 0.1 by construction in the second order; what it is after the exclusion in the first);
- ``top_ranked_in_flight``: of the 10 highest-scored stored levels, how many are in flight
  (``top_level_in_flight``: whether the highest is);
- ``tv``: the total-variation distance between the two orders' distributions.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

# Appended, so that PYTHONPATH can point at the tree that wrote the checkpoints: a buffer
# checkpointed by an older groove is read, and its distributions computed, by that groove.
sys.path.append(str(Path(__file__).resolve().parents[1]))
from groove_core.curriculum.plr import LevelSampler  # noqa: E402
from services.checkpoints import Checkpointer, abstract_state  # noqa: E402
try:
    from services.config import job as config  # noqa: E402
except ImportError:  # the tree of the confirmation's runs (e360fff) has one config module
    import services.config as config  # noqa: E402

TEMPERATURES = (0.1, 1.0)


def eligible_only(sampler: LevelSampler, buffer):
    """The second order: ranks and staleness among the eligible levels, then mixed. The same
    as main's ``LevelSampler(rank_among="eligible").replay_distribution``, written out here
    because the checkpoints are read by the tree that wrote them, which lacks that option."""
    eligible = sampler.eligible(buffer)
    return sampler.sample_probabilities(buffer.replace(filled=eligible))


def figures(sampler: LevelSampler, buffer) -> dict:
    eligible = np.asarray(sampler.eligible(buffer))
    filled = np.asarray(buffer.filled)
    rho = sampler.staleness_coef
    today = np.asarray(sampler.replay_distribution(buffer), np.float64)
    other = np.asarray(eligible_only(sampler, buffer), np.float64)
    # The staleness term's share of today's replay mass, after the exclusion.
    p_c = np.asarray(sampler.staleness_probabilities(buffer), np.float64)
    p_all = np.asarray(sampler.sample_probabilities(buffer), np.float64)
    share_today = rho * p_c[eligible].sum() / p_all[eligible].sum()
    scores = np.where(filled, np.asarray(buffer.scores), -np.inf)
    top10 = np.argsort(-scores)[:10]
    out = {"stored": int(filled.sum()), "eligible": int(eligible.sum()),
           "top_ranked_in_flight": int((filled[top10] & ~eligible[top10]).sum()),
           "top_level_in_flight": bool(filled[top10[0]] and not eligible[top10[0]]),
           "tv": float(0.5 * np.abs(today - other).sum())}
    for name, p, share in (("today", today, share_today), ("eligible_only", other, rho)):
        out[name] = {"top": float(p.max()), "effective_levels": float(1.0 / np.square(p).sum()),
                     "staleness_share": float(share)}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=Path, required=True, help="the confirmation campaign's runs/ (groove-N/ckpt)")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()
    rows = []
    for run in sorted(args.runs.glob("groove-*")):
        seed = int(run.name.split("-")[1])
        job = config.resolve("cpu", overrides=[f"seed={seed}", "curriculum.score=algorithmic_regret"])
        ckpt = Checkpointer(run / "ckpt")
        base = trainer_sampler(job)
        for step in ckpt.steps():
            buffer = ckpt.restore(abstract_state(job), step=step).state.buffer
            for beta in TEMPERATURES:
                row = {"run": run.name, "step": step, "beta": beta,
                       **figures(dataclasses.replace(base, temperature=beta), buffer)}
                rows.append(row)
                print(json.dumps(row), flush=True)
    summary = {}
    for beta in TEMPERATURES:
        sel = [r for r in rows if r["beta"] == beta]
        summary[str(beta)] = {
            f"{order}.{key}": statistics.median(r[order][key] for r in sel)
            for order in ("today", "eligible_only") for key in ("top", "effective_levels", "staleness_share")}
        summary[str(beta)]["tv"] = statistics.median(r["tv"] for r in sel)
        summary[str(beta)]["buffers"] = len(sel)
    summary["top_ranked_in_flight_median"] = statistics.median(r["top_ranked_in_flight"] for r in rows)
    args.out.write_text(json.dumps({"summary": summary, "buffers": rows}, indent=1) + "\n")
    print(json.dumps({"summary": summary}))


def trainer_sampler(job) -> LevelSampler:
    """The run's own `LevelSampler` (its capacity, ρ, prioritisation)."""
    from groove_core.metatrain import trainer_for

    return trainer_for(job.global_core()).curriculum.sampler


if __name__ == "__main__":
    jnp.zeros(())  # JAX up before the restores
    main()
