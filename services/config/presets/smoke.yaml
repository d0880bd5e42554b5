# A tiny run for tests and a first look: finishes in well under a minute on a laptop CPU
# (most of it JAX compilation). Not a learning configuration.
seed: 0
num_lifetimes: 4
eval_episodes: 8
meta:
  num_inner_updates: 2   # K
  rollout_len: 10        # T
  num_envs: 8
lpg:
  hidden: 16
levels:
  min_size: 4
  max_size: 5
  wall_cells: 4   # over the padded 5×5 grid
  max_steps_range: [10, 50]
  lifetime_range: [4, 10]   # agent updates: a full lifetime ends within 2-5 meta-steps
curriculum:
  capacity: 16
  replay_prob: 0.5
max_steps: 6
checkpoint_every: 3
log_every: 1
top_levels: 2
experiment: groove-smoke
