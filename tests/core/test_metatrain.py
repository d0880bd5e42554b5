"""The single-process meta-training loop: reproducible, staggered, nothing lost, robust."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from groove_core.curriculum import antagonist_cache
from groove_core.envs.levels import LevelDistribution
from groove_core.lpg.meta import MetaConfig
from groove_core.lpg.rule import LPGRule
from groove_core.metatrain import CurriculumConfig, MetaTrainConfig, trainer_for

TINY = MetaTrainConfig(
    num_lifetimes=4,
    meta=MetaConfig(num_envs=4, num_inner_updates=2, rollout_len=6),
    lpg=LPGRule(hidden=8),
    levels=LevelDistribution(max_size=4, max_walls=2, max_objects=2, max_steps_range=(8, 16), lifetime_range=(4, 8)),
    curriculum=CurriculumConfig(capacity=8),
    eval_episodes=4,
)


@pytest.fixture(scope="module")
def trainer():
    return trainer_for(TINY)


@pytest.fixture(scope="module")
def run(trainer):
    """Six meta-steps from the seed, keeping every state and metrics dict."""
    states, logs = [trainer.init()], []
    for _ in range(6):
        state, metrics = trainer.step(states[-1])
        states.append(state)
        logs.append(metrics)
    return states, logs


def _leaves_equal(a, b):
    return all(np.array_equal(x, y, equal_nan=True) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_run_is_a_function_of_its_seed(trainer, run):
    states, _ = run
    state = trainer.init()
    for _ in range(3):
        state, _ = trainer.step(state)
    assert _leaves_equal(state, states[3])


def test_stepping_a_saved_state_continues_exactly(trainer, run):
    states, _ = run
    restored = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), states[2])
    for _ in range(4):
        restored, _ = trainer.step(restored)
    assert _leaves_equal(restored, states[6])


def test_eta_changes_and_metrics_are_finite(run):
    states, logs = run
    delta = [np.abs(np.asarray(a) - np.asarray(b)).max() for a, b in zip(jax.tree.leaves(states[0].eta), jax.tree.leaves(states[-1].eta))]
    assert max(delta) > 0
    for m in logs:
        assert np.isfinite(m["meta/loss"]) and np.isfinite(m["meta/grad_norm"])
        assert m["meta/skipped"] == 0


def test_lifetimes_are_staggered(trainer):
    life = trainer.init().lifetimes
    ages = np.asarray(life.age)
    lengths = np.asarray(life.length)
    assert len(set((lengths - ages).tolist())) > 1, "every lifetime would end on the same meta-step"
    assert (ages % TINY.meta.num_inner_updates == 0).all() and (ages < lengths).all()


def test_every_ended_lifetime_is_reported_and_replaced(run):
    states, logs = run
    ended = sum(m["lifetime/ended"] for m in logs)
    assert ended == int(states[-1].lifetimes_ended) > 0
    buf = states[-1].buffer
    ids = np.asarray(buf.ids)[np.asarray(buf.filled)]
    assert len(ids) == len(set(ids.tolist())) and 0 < len(ids) <= ended
    assert (np.asarray(states[-1].lifetimes.age) < np.asarray(states[-1].lifetimes.length)).all()


def test_antagonist_is_cached_for_every_level_in_flight(run):
    states, _ = run
    for state in states:
        _, count = antagonist_cache.lookup(state.cache, state.lifetimes.level_ids)
        assert (np.asarray(count) > 0).all()


def test_regret_is_antagonist_minus_agent(run):
    _, logs = run
    for m in logs:
        if m["lifetime/ended"]:
            assert m["lifetime/score"] == pytest.approx(m["lifetime/a2c_return"] - m["lifetime/return"], abs=1e-5)


def test_non_finite_meta_gradient_is_skipped_not_applied(trainer, run):
    states, _ = run
    state = states[1]
    levels = state.lifetimes.levels
    bad = levels.replace(obj_reward=levels.obj_reward.at[0].set(jnp.nan))
    poisoned = state.replace(lifetimes=state.lifetimes.replace(levels=bad))
    eta, opt_state, _, _, _, grad_norm, finite = trainer._meta_step(
        poisoned.eta, poisoned.opt_state, poisoned.lifetimes, jax.random.PRNGKey(0)
    )
    assert not bool(finite) and not np.isfinite(float(grad_norm))
    assert _leaves_equal(eta, state.eta) and _leaves_equal(opt_state, state.opt_state)


def test_restart_touches_only_the_listed_rows(trainer):
    """`lifetimes.restart` on a padded row list: listed rows get fresh agents drawn from
    their own entry of split(key, L), new levels and ids, age 0; every other row, and
    the padding, changes nothing."""
    from groove_core import lifetimes as lt
    from groove_core.lpg.meta import init_agent_state

    life = trainer.init().lifetimes
    other = trainer.init().lifetimes.replace(level_ids=jnp.arange(100, 104, dtype=jnp.int32))
    key = jax.random.PRNGKey(7)
    rows, valid = jnp.array([2, 0, 2, 2]), jnp.array([True, True, False, False])
    new_levels = jax.tree.map(lambda x: x[jnp.array([1, 3, 0, 0])], other.levels)
    new_ids = jnp.array([101, 103, 100, 100], jnp.int32)
    out = trainer._restart(key, life, rows, valid, new_levels, new_ids)
    for r in (1, 3):
        assert _leaves_equal(jax.tree.map(lambda x: x[r], out), jax.tree.map(lambda x: x[r], life))
    keys = jax.random.split(key, 4)
    for j, r in enumerate((2, 0)):
        row = jax.tree.map(lambda x: x[r], out)
        level = jax.tree.map(lambda x: x[j], new_levels)
        fresh = init_agent_state(keys[r], trainer.env, trainer.agent, trainer.rule, level, TINY.meta)
        assert _leaves_equal(row.agents, fresh) and _leaves_equal(row.levels, level)
        assert int(row.level_ids) == int(new_ids[j]) and int(row.age) == 0
        assert int(row.length) == int(lt.lifetime_lengths(level.lifetime, TINY.meta.num_inner_updates))


def test_a_step_draws_levels_only_for_the_lifetimes_that_end(run):
    """Fresh ids are handed out only to ended lifetimes that were not given a replay."""
    states, logs = run
    for before, after, m in zip(states, states[1:], logs):
        handed = int(after.buffer.next_id) - int(before.buffer.next_id)
        changed = int(np.sum(np.asarray(after.lifetimes.level_ids) != np.asarray(before.lifetimes.level_ids)))
        assert changed <= handed + round(m.get("buffer/replay_fraction", 0.0) * m["lifetime/ended"]) <= m["lifetime/ended"]
        assert handed == round((1 - m.get("buffer/replay_fraction", 0.0)) * m["lifetime/ended"])
