# A fidelity arm against the confirmation's GROOVE: a PLR buffer of 160 levels, which fills by
# mid-run, rather than our default 500, which never fills at this scale (the paper's holds 4000). Written after the runs, as the description of a
# study that was not pre-registered: its comparisons are exploratory, whatever the keys call them.
# The three capacity-160 runs (seeds 3-5, trained at e360fff like the control) are in
# docs/results/groove_vs_lpg/fidelity/, the control's five in docs/results/groove_vs_lpg/confirm/:
#   groove campaign report --plan campaigns/fidelity_cap160.yaml \
#       --dir docs/results/groove_vs_lpg/fidelity --dir docs/results/groove_vs_lpg/confirm
campaign: fidelity-cap160
description: PLR capacity 160 (a buffer that fills) against 500 (ours), GROOVE otherwise; exploratory
preset: cpu
overrides: {log_every: 1, metatest_levels: 32, metatest_seeds: 2, metatest_updates: null}
arms:
  groove_cap160: {curriculum.score: algorithmic_regret, curriculum.capacity: 160, seeds: 3-5}
  groove: {curriculum.score: algorithmic_regret}
seeds: 3-7
checkpoint: best
sets:
  mazes64: {levels: "maze_g1:64", agent_seeds: 2}
  mazes16: {levels: "maze:16", agent_seeds: 2}
  heldout: {levels: "heldout:64", agent_seeds: 2}
primary: {a: groove_cap160, b: groove, set: mazes64, normalisation: optimal, alternative: two-sided}
exploratory:
  - {a: groove_cap160, b: groove, set: mazes16, normalisation: optimal, alternative: two-sided}
  - {a: groove_cap160, b: groove, set: heldout, normalisation: optimal, alternative: two-sided}
multiplicity: none
preregistered: false
smallest_effect: 0.05
spread: 0.09
