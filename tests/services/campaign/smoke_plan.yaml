# A campaign at toy sizes for the tests: 2 arms × 2 seeds of the smoke preset, scored on one level.
campaign: smoke-campaign
preset: smoke
overrides: {max_steps: 6, checkpoint_every: 3, metatest_every: 3, metatest_levels: 2, metatest_seeds: 1,
            metatest_updates: 3, system_metrics_every_s: 0}
arms:
  lpg: {curriculum.score: uniform}
  groove: {curriculum.score: algorithmic_regret}
seeds: [0, 1]
checkpoint: best
sets:
  dense: {levels: "dense", agent_seeds: 1, baseline_seeds: 1, eval_episodes: 8, updates: 3}
primary: {a: groove, b: lpg, set: dense, normalisation: optimal, alternative: greater}
smallest_effect: 0.1
spread: 0.1
rules: {retries: 1}
