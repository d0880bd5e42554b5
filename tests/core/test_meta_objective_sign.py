"""The meta-objective points the right way: meta-training must make η train better agents.

The finite-difference test checks the meta-gradient against the same loss, so it passes
whatever that loss's sign. This one does not: a short meta-training on tiny Grid-Worlds
must raise the return of fresh agents trained with η on levels it never saw, against the
untrained η on the same levels and agent keys. With the sign of `lifetime_meta_loss`'s
loss flipped (``+objective``) it fails: checked by hand on 2026-12-20, the mean return went
from 0.061 to 0.459 with the real sign and from 0.061 to 0.004 with the flipped one.
"""

import jax
import numpy as np

from groove_core.envs.levels import LevelDistribution, gridworld_for
from groove_core.evaluation.heldout import heldout_levels
from groove_core.evaluation.train import make_train_batch
from groove_core.lpg.meta import MetaConfig
from groove_core.lpg.rule import LPGRule
from groove_core.metatrain import CurriculumConfig, MetaTrainConfig, trainer_for

LEVELS = LevelDistribution(max_size=4, wall_cells=2, max_objects=2, max_steps_range=(8, 16), lifetime_range=(20, 40))
CONFIG = MetaTrainConfig(
    num_lifetimes=8, meta_lr=3e-3, meta=MetaConfig(num_envs=8, num_inner_updates=2, rollout_len=8),
    lpg=LPGRule(hidden=16), levels=LEVELS, curriculum=CurriculumConfig(capacity=16, score="uniform"),
    eval_episodes=8, track_normalized_return=False,
)
META_STEPS = 60
TEST_LEVELS, AGENT_SEEDS, UPDATES = 16, 2, 40


def test_meta_training_raises_the_return_it_is_meant_to_raise():
    trainer = trainer_for(CONFIG)
    state = trainer.init()
    eta0 = state.eta
    for _ in range(META_STEPS):
        state, _ = trainer.step(state)
    # Fresh agents on levels drawn under a key of their own (never trained on), the
    # same keys for both η: only η differs.
    env = gridworld_for(LEVELS)
    levels = jax.tree.map(lambda a: np.repeat(a, AGENT_SEEDS, axis=0),
                          jax.device_get(heldout_levels(TEST_LEVELS, 0x51C9, LEVELS)))
    keys = jax.random.split(jax.random.key(7), TEST_LEVELS * AGENT_SEEDS)
    train = make_train_batch(env, trainer.agent, CONFIG.lpg, UPDATES, num_envs=8, rollout_len=8,
                             num_eval_episodes=16)
    before = float(np.mean(train(keys, levels, eta0).final_return))
    after = float(np.mean(train(keys, levels, state.eta).final_return))
    assert after > before + 0.1, (before, after)
