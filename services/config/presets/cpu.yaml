# The CPU learning configuration: meta-trains on an idle 2-core CPU in about 14 minutes
# (800 meta-steps) to an η that beats the untrained one on held-out levels (see
# experiments/cpu_learning.py and the core issue's note). Small grids (≤ 6×6, ≤ 3
# objects, short episodes) keep tabular tables and lifetimes cheap; an LSTM of 64 units
# and a 5× larger meta learning rate than the paper's suit the smaller network.
seed: 0
num_lifetimes: 16
meta_lr: 5.0e-4
meta:
  num_inner_updates: 5   # K
  rollout_len: 20        # T
  num_envs: 32
lpg:
  hidden: 64
  cell: lstm
levels:
  max_size: 6
  wall_cells: 7   # over the padded 6×6 grid: the public code's `small` mode
  max_objects: 3
  max_steps_range: [20, 100]
  lifetime_range: [50, 150]   # agent updates
curriculum:
  score: algorithmic_regret
  capacity: 500
  replay_prob: 0.5
  min_fill: 0.05
antagonist:
  algo: a2c
max_steps: 800
checkpoint_every: 50
# A Grid-World meta-test of the current η at step 0 and every 200 meta-steps (8 validation
# levels of the training distribution × 2 seeds, 150 agent updates each), as Ray tasks
# beside training; its IQM picks the best checkpoint, which is kept.
metatest_every: 200
metatest_levels: 8
metatest_seeds: 2
metatest_updates: 150
# MLflow gets one row per 10 meta-steps: each metric the mean over them, 0/1 series
# (lifetime/ended, buffer/replay_fraction) the fraction; every raw step is in the run's
# series/raw_metrics.jsonl.gz artifact.
log_every: 10
experiment: groove-cpu
