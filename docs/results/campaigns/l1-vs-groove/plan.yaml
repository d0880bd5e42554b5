# L1 value loss against algorithmic regret as GROOVE's level score, pre-registered.
#
# Why: in an exploratory rerun (3 runs of PLR's episodic L1 value loss, seeds 3-5) every L1
# run scored above all ten GROOVE and LPG runs of the confirmation on the 64 fresh mazes of
# generator 1 (+0.190 over GROOVE, p 0.036 before correcting for 6 comparisons). Those seeds
# and those mazes suggested the hypothesis, so neither tests it: this campaign trains seeds
# never used before (8-13) and scores on mazes of a generator never scored (generator 2).
#
# H1: meta-trained with the same configuration, the L1-value-loss curriculum gives a higher
# per-run IQM (optimal-normalised) on perfect 13x13 mazes of generator 2 than algorithmic
# regret. One-sided.
#
# The design detects large effects only: 6 against 6 runs at the SD 0.09 of per-run IQMs seen
# over seeds has power 0.85 at a difference of 0.15, and about 0.2 at 0.05. A difference the
# size of the exploratory one (0.19) would be found; a small one would not, and the report
# says "inconclusive" for that case, with the interval the data rule out.
campaign: l1-vs-groove
description: PLR's L1 value loss against algorithmic regret as the level score, seeds 8-13, mazes of generator 2
preset: cpu
# the confirmation's configuration: validation on 32 levels x 2 agent seeds at each level's lifetime
overrides: {log_every: 1, metatest_levels: 32, metatest_seeds: 2, metatest_updates: null}
arms:
  l1: {curriculum.score: l1_value_loss}
  groove: {curriculum.score: algorithmic_regret}
seeds: 8-13
checkpoint: best   # each run's highest validation IQM; validation levels are the run's own, apart from every test set
sets:
  mazes_g2: {levels: "maze_g2:64", agent_seeds: 2, baseline_seeds: 2, eval_episodes: 64}
# No held-out set: `groove metatest --eta` draws held-out levels from the default level
# distribution, not from the one a run trained on (the cpu preset's smaller grids), so they
# would not be the training distribution's held-out levels.
primary: {a: l1, b: groove, set: mazes_g2, normalisation: optimal, statistic: iqm, test: permutation,
          alternative: greater, alpha: 0.05}
secondary:
  # the paper's normalisation on the same set
  - {a: l1, b: groove, set: mazes_g2, normalisation: a2c, alternative: greater}
  # the first confirmation's η (trained at e360fff), scored on the same new mazes
  - {a: l1, b: lpg_confirmation, set: mazes_g2, normalisation: optimal, alternative: greater}
  - {a: groove_confirmation, b: lpg_confirmation, set: mazes_g2, normalisation: optimal, alternative: greater}
exploratory:
  # the same arm trained at two commits: a check that the training code did not move the arm
  - {a: groove, b: groove_confirmation, set: mazes_g2, normalisation: optimal, alternative: two-sided}
multiplicity: holm
smallest_effect: 0.15
spread: 0.09   # SD of per-run IQM over seeds 3-7 of the confirmation, on the fresh mazes
rules:
  retries: 1             # a failed run is resumed from its checkpoints once more, then reported as failed
  exclusions: none       # a run that collapses is kept and reported
  incomplete: incomplete # the outcome while any planned run of l1 or groove is unscored, whatever the numbers
external:
  groove_confirmation:
    - docs/results/groove_vs_lpg/confirm/runs/groove-3/eta_best.groove
    - docs/results/groove_vs_lpg/confirm/runs/groove-4/eta_best.groove
    - docs/results/groove_vs_lpg/confirm/runs/groove-5/eta_best.groove
    - docs/results/groove_vs_lpg/confirm/runs/groove-6/eta_best.groove
    - docs/results/groove_vs_lpg/confirm/runs/groove-7/eta_best.groove
  lpg_confirmation:
    - docs/results/groove_vs_lpg/confirm/runs/lpg-3/eta_best.groove
    - docs/results/groove_vs_lpg/confirm/runs/lpg-4/eta_best.groove
    - docs/results/groove_vs_lpg/confirm/runs/lpg-5/eta_best.groove
    - docs/results/groove_vs_lpg/confirm/runs/lpg-6/eta_best.groove
    - docs/results/groove_vs_lpg/confirm/runs/lpg-7/eta_best.groove
