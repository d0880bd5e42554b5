# The pre-registered GROOVE-vs-LPG confirmation (docs/preregistration.md), written as a plan.
# Its ten runs were trained at e360fff and scored before campaigns existed; their files are
# in docs/results/groove_vs_lpg/confirm/, laid out as a campaign's, so the report reads them:
#   groove campaign report --plan campaigns/groove_vs_lpg_confirmation.yaml --dir docs/results/groove_vs_lpg/confirm
# The pre-registration stated no smallest effect of interest; 0.05 and the SD 0.09 of per-run
# IQMs over seeds are the figures the power was later computed at.
campaign: groove-vs-lpg-confirmation
description: GROOVE (algorithmic-regret PLR) against LPG (uniform levels), seeds 3-7, pre-registered
preset: cpu
overrides: {log_every: 1, metatest_levels: 32, metatest_seeds: 2, metatest_updates: null}
arms:
  groove: {curriculum.score: algorithmic_regret}
  lpg: {curriculum.score: uniform}
seeds: 3-7
checkpoint: best
sets:
  mazes64: {levels: "maze_g1:64", agent_seeds: 2}
  mazes16: {levels: "maze:16", agent_seeds: 2}
  heldout: {levels: "heldout:64", agent_seeds: 2}
  openmaze64: {levels: "openmaze_g1:64", agent_seeds: 2}
  maze7_64: {levels: "maze7_g1:64", agent_seeds: 2}
  maze150_64: {levels: "maze150_g1:64", agent_seeds: 2}
primary: {a: groove, b: lpg, set: mazes64, normalisation: optimal, alternative: greater, alpha: 0.05}
secondary:
  - {a: groove, b: lpg, set: mazes64, normalisation: a2c}
  - {a: groove, b: lpg, set: mazes16, normalisation: optimal}
  - {a: groove, b: lpg, set: mazes16, normalisation: a2c}
  - {a: groove, b: lpg, set: heldout, normalisation: optimal, alternative: two-sided}
  - {a: groove, b: lpg, set: heldout, normalisation: a2c, alternative: two-sided}
  - {a: groove, b: lpg, set: mazes64, normalisation: optimal, checkpoint: last}
  - {a: groove, b: lpg, set: mazes16, normalisation: optimal, checkpoint: last}
  - {a: groove, b: lpg, set: heldout, normalisation: optimal, alternative: two-sided, checkpoint: last}
exploratory:
  - {a: groove, b: lpg, set: openmaze64, normalisation: optimal}
  - {a: groove, b: lpg, set: maze7_64, normalisation: optimal}
  - {a: groove, b: lpg, set: maze150_64, normalisation: optimal}
multiplicity: none   # the pre-registration: secondary tests read as supporting or not, uncorrected
smallest_effect: 0.05
spread: 0.09
rules: {retries: 1, exclusions: none, incomplete: incomplete}
