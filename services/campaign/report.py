"""`groove campaign report`: the plan's outcome, as the plan defined it, from the runs' files.

For each comparison of the plan (primary, secondary, exploratory): each run's task vector on
the set (agent seeds averaged per task, normalised as the comparison says; a task any run of
either arm cannot score is dropped for both and listed), each run's statistic (IQM or mean
over its tasks), the difference in the mean per-run statistic with a 95 % interval from
resampling whole runs within each arm, the exact permutation p over runs (two-sided doubles
the smaller tail, scipy's convention) and Welch's. Secondary p are adjusted for multiplicity
as the plan says; exploratory ones are not, and are labelled so.

The primary outcome:
- greater (less): **confirmed** when p ≤ α; **refuted** when the mean per-run difference is
  ≤ 0 (≥ 0); **inconclusive** otherwise: the data then rule out only what the interval excludes;
- two-sided: **confirmed** (the arms differ) when p ≤ α, else **inconclusive**;
- with a planned run of either arm unscored: the plan's ``rules.incomplete`` name, whatever
  the numbers, the partial figures labelled so.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from services.campaign import deviations, layout, power
from services.campaign.layout import Campaign
from services.campaign.plan import Comparison, Plan

NORMALISATION_KEYS = {"optimal": "normalized_optimal", "a2c": "normalized"}


def task_vector(result: dict, normalisation: str) -> dict[str, float]:
    """Per task, the mean over agent seeds of the normalised score (NaN where undefined)."""
    key = NORMALISATION_KEYS[normalisation]
    out = {}
    for name, e in result["envs"].items():
        vals = np.array([np.nan if v is None else v for v in e.get(key) or [None]], np.float64)
        out[name] = float(np.mean(vals))
    return out


def statistic(row: np.ndarray, name: str) -> float:
    from groove_core.evaluation import run_stats

    return run_stats.AGGREGATE_FNS[name](row[None, :])


def comparison(c: Campaign, plan: Plan, comp: Comparison) -> dict:
    from groove_core.evaluation import run_stats

    which = comp.checkpoint or plan.checkpoint
    runs = {arm: _arm_runs(c, plan, arm) for arm in (comp.a, comp.b)}
    results = {arm: {name: layout.read_json(c.run_dir(arm, seed) / f"{comp.set}.{layout.CHECKPOINTS[which]}.json")
                     for name, seed in rs} for arm, rs in runs.items()}
    present = {arm: {n: r for n, r in rs.items() if r is not None} for arm, rs in results.items()}
    out = {"label": comp.label, "a": comp.a, "b": comp.b, "set": comp.set, "checkpoint": which,
           "normalisation": comp.normalisation, "statistic": comp.statistic, "alternative": comp.alternative,
           "alpha": comp.alpha, "planned": {arm: [n for n, _ in rs] for arm, rs in runs.items()},
           "missing": {arm: [n for n, r in rs.items() if r is None] for arm, rs in results.items()}}
    if any(len(v) == 0 for v in present.values()):
        return {**out, "complete": False, "arms": {}}
    vectors = {arm: {n: task_vector(r, comp.normalisation) for n, r in rs.items()} for arm, rs in present.items()}
    first = next(iter(next(iter(present.values())).values()))
    tasks = [t for t in first["envs"] if all(t in v for vs in vectors.values() for v in vs.values())]
    matrices = {arm: np.array([[v[t] for t in tasks] for v in vs.values()]) for arm, vs in vectors.items()}
    kept, kept_tasks, dropped = run_stats.common_tasks(matrices, tasks)
    per_run = {arm: [statistic(row, comp.statistic) for row in kept[arm]] for arm in kept}
    arms = {arm: {"runs": list(present[arm]), "per_run": per_run[arm], "mean": float(np.mean(per_run[arm])),
                  "ci": run_stats.mean_ci(per_run[arm])} for arm in kept}
    xa, xb = np.array(per_run[comp.a]), np.array(per_run[comp.b])
    both = xa.size > 1 and xb.size > 1
    out.update(complete=not any(out["missing"].values()), tasks=len(kept_tasks), dropped_tasks=dropped, arms=arms,
               difference=float(xa.mean() - xb.mean()),
               difference_ci=run_stats.mean_difference_ci(xa, xb) if both else None,
               permutation=run_stats.permutation_p(xa, xb, comp.alternative) if both else None,
               welch=run_stats.welch(xa, xb, comp.alternative) if both else None)
    return out


def _arm_runs(c: Campaign, plan: Plan, arm: str) -> list[tuple[str, int]]:
    seeds = range(len(plan.external[arm])) if arm in plan.external else plan.seeds_of(arm)
    return [(layout.run_name(arm, s), s) for s in seeds]


def outcome(plan: Plan, primary: dict) -> dict:
    alt, alpha = plan.primary.alternative, plan.primary.alpha
    if not primary.get("complete") or primary.get("permutation") is None:
        return {"outcome": plan.rules.incomplete, "why": "planned runs are missing their scores: "
                + ", ".join(n for v in primary["missing"].values() for n in v)}
    p, d = primary["permutation"]["p"], primary["difference"]
    if not plan.preregistered:  # a test chosen after seeing the runs confirms nothing
        return {"outcome": f"exploratory (not pre-registered): p {'below' if p <= alpha else 'not below'} α"}
    if p <= alpha:
        verdict = "confirmed"
    elif (alt == "greater" and d <= 0) or (alt == "less" and d >= 0):
        verdict = "refuted"
    else:
        verdict = "inconclusive"
    return {"outcome": verdict}


def adjust(ps: list[float | None], rule: str) -> list[float | None]:
    """Bonferroni or Holm (step-down) adjusted p; None stays None."""
    idx = [i for i, p in enumerate(ps) if p is not None]
    m = len(idx)
    out: list[float | None] = list(ps)
    if rule == "none" or m == 0:
        return out
    if rule == "bonferroni":
        for i in idx:
            out[i] = min(1.0, ps[i] * m)
        return out
    running = 0.0
    for rank, i in enumerate(sorted(idx, key=lambda i: ps[i])):
        running = max(running, min(1.0, (m - rank) * ps[i]))
        out[i] = running
    return out


def build(c: Campaign, plan: Plan, record: dict | None = None) -> dict:
    comps = [(role, comp, comparison(c, plan, comp)) for role, comp in plan.comparisons]
    secondary = [r for role, _, r in comps if role == "secondary"]
    for r, q in zip(secondary, adjust([(r.get("permutation") or {}).get("p") for r in secondary], plan.multiplicity)):
        r["p_adjusted"] = q
        r["multiplicity"] = plan.multiplicity
    primary = comps[0][2]
    record = c.record if record is None else record
    sd = (record.get("power") or {}).get("sd", plan.spread)
    n_a, n_b = (len(primary["arms"].get(a, {}).get("runs", [])) for a in (plan.primary.a, plan.primary.b))
    achieved = {"effect": plan.smallest_effect, "sd": sd, "runs": [n_a, n_b],
                "power": power.permutation_power(n_a, n_b, plan.smallest_effect, sd, plan.primary.alpha,
                                                 plan.primary.alternative) if sd else None}
    if primary.get("arms") and all(len(v["per_run"]) > 1 for v in primary["arms"].values()):
        observed = power.pooled_sd([v["per_run"] for v in primary["arms"].values()])
        achieved["observed_sd"] = observed
        achieved["power_at_observed_sd"] = power.permutation_power(n_a, n_b, plan.smallest_effect, observed,
                                                                   plan.primary.alpha, plan.primary.alternative)
    return {"campaign": plan.name, "commit": record.get("commit"), "plan_sha256": record.get("plan_sha256"),
            "parent_run_id": c.parent_run_id if c.record else record.get("parent_run_id"), **outcome(plan, primary),
            "primary": primary, "secondary": secondary,
            "exploratory": [r for role, _, r in comps if role == "exploratory"],
            "power": {"planned": record.get("power"), "achieved": achieved},
            "runs": run_table(c, plan), "deviations": find_deviations(c, plan)}


def run_table(c: Campaign, plan: Plan) -> list[dict]:
    rows = []
    arms = list(plan.arms) + list(plan.external)
    for arm in arms:
        for name, seed in _arm_runs(c, plan, arm):
            rec = c.trained(arm, seed) or {}
            row = {"run": name, "arm": arm, "seed": seed, "run_id": rec.get("run_id"),
                   "eta_sha256": ((rec.get("eta") or {}).get(plan.checkpoint) or {}).get("sha256"), "scores": {}}
            for set_name in plan.sets:
                f = c.score_file(arm, seed, set_name, plan.checkpoint)
                if f.exists():
                    result = layout.read_json(f)
                    row["scores"][set_name] = {
                        n: statistic(np.array([v for v in task_vector(result, n).values() if math.isfinite(v)]),
                                     plan.primary.statistic) for n in ("optimal", "a2c")}
                    row["step"] = (result.get("source") or {}).get("step", row.get("step"))
            rows.append(row)
    return rows


def find_deviations(c: Campaign, plan: Plan) -> list[dict]:
    out = [{"run": "campaign", "kind": "parent_run_recreated",
            "text": f"the registration's MLflow parent run {p['replaces']} was lost with the store that held it; runs "
                    f"started from {p['created']} on are children of {p['run_id']}, recreated from campaign.json "
                    "(the registration as committed)"}
           for p in layout.read_json(c.dir / "parent_runs.json", [])]
    for arm, seed in plan.runs + plan.external_runs:
        name = layout.run_name(arm, seed)
        rec, attempts = c.trained(arm, seed), c.attempts(arm, seed)
        if rec is None:
            failed = sum(a.get("status") == "FAILED" for a in attempts)
            text = (f"failed {failed}× (more than the plan's {plan.rules.retries} retries); not trained" if
                    failed > plan.rules.retries else "not trained yet")
            out.append({"run": name, "kind": "missing_run", "text": text})
            continue
        for d in deviations.run_deviations(rec, attempts):
            out.append({"run": name, **d})
        needed = [(s, plan.checkpoint) for s in plan.sets] if arm in plan.external else plan.scores_needed
        lacking = [f"{s}.{w}" for s, w in needed if not c.score_file(arm, seed, s, w).exists()]
        if lacking:
            out.append({"run": name, "kind": "missing_scores", "sets": lacking, "text": f"not scored on {', '.join(lacking)}"})
    return out


# -- writing ------------------------------------------------------------------------------------


def _fmt(x, nd=3) -> str:
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:+.{nd}f}" if nd else str(x)


def sentence(report: dict, plan: Plan) -> str:
    p = report["primary"]
    head = (f"Primary ({p['label']}, per-run {p['statistic'].upper()}, exact permutation over runs): "
            f"**{report['outcome']}**")
    if p.get("permutation") is None:
        return head + f" ({report.get('why', 'no runs scored')})."
    ci = p["difference_ci"]
    return (head + f": mean per-run difference {_fmt(p['difference'])} [{_fmt(ci[0]) if ci else '–'}, "
            f"{_fmt(ci[1]) if ci else '–'}], p {p['permutation']['p']:.3f} (α {p['alpha']:g}; "
            f"{len(p['arms'][p['a']]['runs'])} against {len(p['arms'][p['b']]['runs'])} runs).")


def markdown(report: dict, plan: Plan) -> str:
    lines = [f"# Campaign {plan.name}", "", sentence(report, plan), ""]
    if any(cp.alternative == "two-sided" for _, cp in plan.comparisons):
        lines.append("A two-sided p below is twice the smaller one-sided tail (scipy's convention), not the share "
                     "of splits with as large a |difference|.")
    ach = report["power"]["achieved"]
    if ach.get("power") is not None:
        lines.append(f"Power at the smallest effect of interest ({plan.smallest_effect:g}) with the runs scored "
                     f"({ach['runs'][0]} against {ach['runs'][1]}, SD {ach['sd']:.3f}): {ach['power']:.2f}"
                     + (f"; at the observed SD {ach['observed_sd']:.3f}: {ach['power_at_observed_sd']:.2f}."
                        if "observed_sd" in ach else "."))
    lines += ["", f"Plan sha256 `{(report.get('plan_sha256') or '')[:12]}`, " + (
                  f"registered at commit `{report['commit'][:10]}`." if report.get("commit") else
                  "not registered (the runs' own commits are in their trained.json)."),
              "", "## Comparisons", "",
              "| role | comparison | tasks | a (mean) | b (mean) | difference [95 % CI] | p | p adjusted | Welch p |",
              "|---|---|---|---|---|---|---|---|---|"]
    for role, rows in (("primary", [report["primary"]]), ("secondary", report["secondary"]),
                       ("exploratory", report["exploratory"])):
        for r in rows:
            if not r.get("arms"):
                lines.append(f"| {role} | {r['label']} | – | – | – | not scored | – | – | – |")
                continue
            ci = r.get("difference_ci")
            perm, welch = r.get("permutation") or {}, r.get("welch") or {}
            lines.append(f"| {role} | {r['label']} | {r['tasks']} | {r['arms'][r['a']]['mean']:.3f} | "
                         f"{r['arms'][r['b']]['mean']:.3f} | {_fmt(r['difference'])} "
                         f"[{_fmt(ci[0]) if ci else '–'}, {_fmt(ci[1]) if ci else '–'}] | "
                         f"{perm.get('p', float('nan')):.3f} | "
                         f"{'%.3f' % r['p_adjusted'] if r.get('p_adjusted') is not None else ('uncorrected' if role == 'exploratory' else '–')} | "
                         f"{welch.get('p', float('nan')):.3f} |")
    lines += ["", "## Runs", "", "| run | arm | seed | step | " + " | ".join(
        f"{s} ({plan.primary.normalisation})" for s in plan.sets) + " |", "|---|---|---|---|" + "---|" * len(plan.sets)]
    for row in report["runs"]:
        cells = [f"{row['scores'][s][plan.primary.normalisation]:.3f}" if s in row["scores"] else "–" for s in plan.sets]
        lines.append(f"| {row['run']} | {row['arm']} | {row['seed']} | {row.get('step', '–')} | " + " | ".join(cells) + " |")
    lines += ["", "## Deviations", ""]
    lines += [f"- {d['run']}: {d['text']}" for d in report["deviations"]] or ["- none found"]
    return "\n".join(lines) + "\n"


def figure(report: dict, plan: Plan, path: Path) -> list[Path]:
    """Each comparison: every run's statistic as a point, each arm's 95 % interval over runs."""
    from services.metatest import figures as style

    plt = style.pyplot()
    rows = [r for r in [report["primary"], *report["secondary"], *report["exploratory"]] if r.get("arms")]
    fig, ax = plt.subplots(figsize=(1.8 * max(1, len(rows)) + 2, 3.8))
    for i, r in enumerate(rows):
        for j, arm in enumerate((r["a"], r["b"])):
            x = i + (j - 0.5) * 0.35
            pts = r["arms"][arm]["per_run"]
            ax.plot([x] * len(pts), pts, "o", ms=4, color=style.color(arm, j), alpha=0.8, label=arm if i == 0 else None)
            ci = r["arms"][arm]["ci"]
            if ci:
                ax.vlines(x + 0.08, *ci, color=style.color(arm, j), lw=3, alpha=0.5)
    ax.set_xticks(range(len(rows)), [f"{r['set']}\n{r['normalisation']}, {r['checkpoint']}" for r in rows], fontsize=7)
    ax.set_ylabel(f"per-run {plan.primary.statistic.upper()}")
    ax.set_title(f"{plan.name}: runs as points, bars = 95 % CI over runs", fontsize=10)
    ax.legend(fontsize=8)
    return style.save(fig, path)
