# The exploratory rerun of the two value-loss scores (positive value loss, L1 value loss) against the
# confirmation's GROOVE and LPG. Written after the runs, as the description of a study that was not
# pre-registered: every comparison is exploratory (L1's lead here is what campaigns/l1_vs_groove.yaml
# then pre-registered, on seeds and levels this study never used). PVL and L1 (seeds 3-5) were
# trained at 13b24e3 and are in docs/results/groove_vs_lpg/fidelity2/; GROOVE and LPG (seeds 3-7,
# trained at e360fff; the two commits train alike, docs/studies/score_arms.md says how that was checked) in
# docs/results/groove_vs_lpg/confirm/:
#   groove campaign report --plan campaigns/fidelity_scores.yaml \
#       --dir docs/results/groove_vs_lpg/fidelity2 --dir docs/results/groove_vs_lpg/confirm
campaign: fidelity-scores
description: positive and L1 value loss against algorithmic regret and uniform; exploratory
preset: cpu
overrides: {log_every: 1, metatest_levels: 32, metatest_seeds: 2, metatest_updates: null}
arms:
  l1: {curriculum.score: l1_value_loss, seeds: 3-5}
  pvl: {curriculum.score: positive_value_loss, seeds: 3-5}
  groove: {curriculum.score: algorithmic_regret}
  lpg: {curriculum.score: uniform}
seeds: 3-7
checkpoint: best
sets:
  mazes64: {levels: "maze_g1:64", agent_seeds: 2}
  mazes16: {levels: "maze:16", agent_seeds: 2}
  heldout: {levels: "heldout:64", agent_seeds: 2}
primary: {a: l1, b: groove, set: mazes64, normalisation: optimal, alternative: two-sided}
exploratory:
  - {a: pvl, b: groove, set: mazes64, normalisation: optimal, alternative: two-sided}
  - {a: l1, b: lpg, set: mazes64, normalisation: optimal, alternative: two-sided}
  - {a: pvl, b: lpg, set: mazes64, normalisation: optimal, alternative: two-sided}
  - {a: l1, b: groove, set: mazes16, normalisation: optimal, alternative: two-sided}
  - {a: pvl, b: groove, set: mazes16, normalisation: optimal, alternative: two-sided}
  - {a: l1, b: groove, set: heldout, normalisation: optimal, alternative: two-sided}
  - {a: pvl, b: groove, set: heldout, normalisation: optimal, alternative: two-sided}
multiplicity: none
preregistered: false
smallest_effect: 0.05
spread: 0.09
