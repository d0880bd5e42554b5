# The GROOVE paper's Table 1-2 (see ../../../shared/REFERENCE.md): one learner of
# 512 lifetimes x 64 envs; `--num-learners N` runs N such batches (data-parallel).
seed: 0
num_lifetimes: 512
meta_lr: 1.0e-4          # Adam
eval_episodes: 64
meta:
  num_inner_updates: 5   # K
  rollout_len: 20        # interactions per agent update
  num_envs: 64
  lifetime_minibatch: 32 # peak memory of 32 lifetimes at a time
  remat: true            # recompute inner updates in the backward pass
lpg:
  hidden: 256
  cell: lstm             # the paper's LSTM (the public code used a GRU)
  policy_lr: 40.0        # tabular SGD, actor 40 / bootstrap head 4, clip 0.5
  y_lr: 4.0
  clip: 0.5
levels:
  min_size: 4
  max_size: 10
  wall_cells: 15  # over the padded 10×10 grid, as the public code
  min_objects: 1
  max_objects: 5
  max_steps_range: [20, 750]
  lifetime_range: [250, 2500]  # agent updates: "a few hundred to 2500"
curriculum:
  score: algorithmic_regret
  capacity: 4000
  replay_prob: 0.5
antagonist:
  algo: a2c
max_steps: 10000
checkpoint_every: 100
# MLflow gets one row per 10 meta-steps: each metric the mean over them, 0/1 series
# (lifetime/ended, buffer/replay_fraction) the fraction; every raw step is in the run's
# series/raw_metrics.jsonl.gz artifact.
log_every: 10
experiment: groove-paper
# A Grid-World meta-test of the current η at step 0 and every 200 meta-steps (a multiple of
# checkpoint_every) on 16 validation levels of the training distribution ×
# 4 seeds, each for its own lifetime, as Ray tasks (GPU fractions where GPUs exist).
metatest_every: 200
metatest_levels: 16
metatest_seeds: 4
