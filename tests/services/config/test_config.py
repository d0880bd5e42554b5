"""Job configuration: presets, files, overrides, validation naming the key (no JAX work)."""

from __future__ import annotations

import dataclasses

import pytest
import yaml

from groove_core.metatrain import MetaTrainConfig
from services.config import job as config
from services.runtime.errors import UsageError


@pytest.mark.parametrize("name", config.PRESETS)
def test_presets_build_and_validate(name):
    cfg = config.resolve(name)
    assert isinstance(cfg, config.TrainJobConfig)
    core = cfg.core()
    assert type(core) is MetaTrainConfig and core.num_lifetimes == cfg.per_learner
    # Every preset key is a real field: nothing in the file is silently ignored.
    raw = config.preset_dict(name)
    assert config.to_dict(config.from_dict(raw)) == config.to_dict(cfg)


def test_paper_preset_is_table_1_2():
    cfg = config.resolve("paper")
    assert (cfg.num_lifetimes, cfg.meta.num_envs, cfg.meta.num_inner_updates, cfg.meta.rollout_len) == (512, 64, 5, 20)
    assert (cfg.curriculum.capacity, cfg.curriculum.replay_prob, cfg.antagonist.algo) == (4000, 0.5, "a2c")
    assert cfg.curriculum.score == "algorithmic_regret" and cfg.meta_lr == 1e-4
    assert (cfg.lpg.cell, cfg.lpg.hidden) == ("lstm", 256)
    assert cfg.meta.remat and 512 % cfg.meta.lifetime_minibatch == 0


def test_bare_resolve_is_cpu_and_smoke_is_small():
    assert config.resolve() == config.resolve("cpu")
    smoke = config.resolve("smoke")
    assert smoke.num_lifetimes <= 8 and smoke.max_steps <= 10 and smoke.levels.lifetime_range[1] <= 20


def test_layers_apply_in_order(tmp_path):
    f = tmp_path / "job.yaml"
    f.write_text(yaml.safe_dump({"meta_lr": 0.002, "curriculum": {"replay_prob": 0.25}, "max_steps": 7}))
    cfg = config.resolve(
        "smoke",
        config_file=f,
        overrides=["curriculum.replay_prob=0.3", "levels.lifetime_range=[12, 14]"],
        flags={"max_steps": 9, "num_learners": None},
    )
    smoke = config.resolve("smoke")
    assert cfg.meta_lr == 0.002  # from the file
    assert cfg.curriculum.replay_prob == 0.3  # the override beats the file
    assert cfg.levels.lifetime_range == (12, 14)
    assert cfg.max_steps == 9  # the flag beats the file; None flags are not applied
    assert cfg.num_learners == smoke.num_learners and cfg.meta == smoke.meta  # the rest from the preset


def test_resolved_config_round_trips_through_yaml():
    cfg = config.resolve("paper", overrides=["meta.critic_clip=2.5", "lifetimes_per_learner=256", "num_learners=2"])
    again = config.from_dict(yaml.safe_load(config.to_yaml(cfg)))
    assert again == cfg


def test_flat_params_cover_every_field():
    cfg = config.resolve("smoke")
    params = config.flat_params(cfg)
    assert params["curriculum.replay_prob"] == "0.5" and params["lpg.hidden"] == "16"
    assert params["meta.lifetime_minibatch"] == "null" and params["stagger"] == "true"
    assert params["levels.lifetime_range"] == "[4, 10]"

    def leaves(obj, prefix=""):
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            yield from leaves(v, prefix + f.name + ".") if dataclasses.is_dataclass(v) else [prefix + f.name]

    assert set(params) == set(leaves(cfg))


@pytest.mark.parametrize(
    "override, key",
    [
        ("nonsense=1", "nonsense"),
        ("curriculum.nonsense=1", "curriculum.nonsense"),
        ("meta.num_envs=many", "meta.num_envs"),
        ("meta.num_envs=2.5", "meta.num_envs"),
        ("stagger=3", "stagger"),
        ("levels.lifetime_range=[1, 2, 3]", "levels.lifetime_range"),
        ("meta=5", "meta"),
        ("num_lifetimes=0", "num_lifetimes"),
        ("num_lifetimes=-4", "num_lifetimes"),
        ("meta.num_envs=0", "meta.num_envs"),
        ("curriculum.capacity=0", "curriculum.capacity"),
        ("curriculum.replay_prob=1.5", "curriculum.replay_prob"),
        ("curriculum.replay_prob=-0.1", "curriculum.replay_prob"),
        ("meta_lr=0", "meta_lr"),
        ("meta_lr=.nan", "meta_lr"),
        ("meta.lifetime_minibatch=3", "meta.lifetime_minibatch"),
        ("curriculum.score=regretish", "curriculum.score"),
        ("antagonist.algo=sac", "antagonist.algo"),
        ("lpg.cell=transformer", "lpg.cell"),
        ("learner_device=tpu", "learner_device"),
        ("learner_backend=threads", "learner_backend"),
        ("checkpoint_every=0", "checkpoint_every"),
        ("max_steps=-1", "max_steps"),
        ("num_learners=0", "num_learners"),
        ("num_scorers=0", "num_scorers"),
        ("lifetimes_per_learner=3", "lifetimes_per_learner"),
        ("experiment=' '", "experiment"),
        ("levels.max_size=40", "levels"),  # the core's LevelDistribution.validate
        ("levels.lifetime_range=[9, 3]", "levels"),
        ("curriculum.prioritisation=best", "curriculum"),  # the core's LevelSampler checks
        ("curriculum.temperature=0", "curriculum"),
        ("levels.wall_cells=40", "levels"),  # more than max_size² = 25 cells
        ("curriculum.min_fill=2", "curriculum.min_fill"),
        ("antagonist.max_seeds=1", "antagonist.max_seeds"),  # below antagonist.seeds
    ],
)
def test_bad_values_are_usage_errors_naming_the_key(override, key):
    with pytest.raises(UsageError) as e:
        config.resolve("smoke", overrides=[override])
    msg = str(e.value)
    assert f"'{key}'" in msg, msg
    assert "\n" not in msg


def test_a_replaced_key_names_its_replacement():
    with pytest.raises(UsageError) as e:
        config.resolve("smoke", overrides=["levels.max_walls=4"])
    assert "'levels.max_walls' was replaced by 'levels.wall_cells'" in str(e.value) and "\n" not in str(e.value)


def test_paper_preset_replays_only_after_a_level_per_lifetime():
    cfg = config.resolve("paper")
    assert cfg.curriculum.min_fill is None  # the code default: the number of lifetimes
    sampler = cfg.curriculum.sampler(cfg.total_lifetimes)
    assert sampler.min_fill_count == cfg.total_lifetimes == 512
    cpu = config.resolve("cpu")
    assert cpu.curriculum.sampler(cpu.total_lifetimes).min_fill_count >= cpu.total_lifetimes


def test_bad_layers_are_usage_errors(tmp_path):
    with pytest.raises(UsageError, match="unknown preset 'huge'"):
        config.resolve("huge")
    with pytest.raises(UsageError, match="no such file"):
        config.resolve("smoke", config_file=tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("meta: [unclosed\n")
    with pytest.raises(UsageError, match="not valid YAML"):
        config.resolve("smoke", config_file=bad)
    bad.write_text("- a list\n")
    with pytest.raises(UsageError, match="mapping"):
        config.resolve("smoke", config_file=bad)
    with pytest.raises(UsageError, match="key=value"):
        config.resolve("smoke", overrides=["meta.num_envs"])


def test_learners_and_the_lifetime_split():
    cfg = config.resolve("paper", flags={"num_learners": 4})
    assert (cfg.per_learner, cfg.total_lifetimes) == (512, 2048)  # data-parallel: N batches
    cfg = config.resolve("paper", overrides=["lifetimes_per_learner=128"], flags={"num_learners": 4})
    assert (cfg.per_learner, cfg.total_lifetimes, cfg.core().num_lifetimes) == (128, 512, 128)  # a fixed total
    with pytest.raises(UsageError, match="'lifetimes_per_learner'"):
        config.resolve("paper", overrides=["lifetimes_per_learner=128"], flags={"num_learners": 2})
    # The minibatch must divide what one learner holds, not the total.
    with pytest.raises(UsageError, match="'meta.lifetime_minibatch'"):
        config.resolve("paper", overrides=["lifetimes_per_learner=16"], flags={"num_learners": 32})


def test_gpu_learners_are_checked_against_the_cluster():
    cfg = config.resolve("smoke", flags={"num_learners": 4})
    assert config.check_cluster(cfg, 0) is False  # auto on a CPU cluster: CPU learners
    assert config.check_cluster(cfg, 8) is True
    with pytest.raises(UsageError, match="'num_learners'.*4 GPU learners.*2 GPUs"):
        config.check_cluster(cfg, 2)
    gpu = config.resolve("smoke", overrides=["learner_device=gpu"])
    with pytest.raises(UsageError, match="'num_learners'"):
        config.check_cluster(gpu, 0)
    cpu = config.resolve("smoke", overrides=["learner_device=cpu"], flags={"num_learners": 16})
    assert config.check_cluster(cpu, 2) is False


def test_resume_may_change_only_run_length_and_logging():
    saved = config.resolve("smoke")
    config.check_resume(saved, dataclasses.replace(saved, max_steps=100, checkpoint_every=7))
    with pytest.raises(UsageError, match="'curriculum.replay_prob' cannot change on --resume"):
        config.check_resume(saved, config.resolve("smoke", overrides=["curriculum.replay_prob=0.1"]))


def test_learner_backend():
    smoke = config.resolve("smoke")
    assert config.use_ray_learners(smoke, use_gpu=False) is False  # one CPU learner: the driver
    assert config.use_ray_learners(smoke, use_gpu=True) is True
    two = config.resolve("smoke", flags={"num_learners": 2})
    assert config.use_ray_learners(two, use_gpu=False) is True
    forced = config.resolve("smoke", overrides=["learner_backend=ray"])
    assert config.use_ray_learners(forced, use_gpu=False) is True
    with pytest.raises(UsageError, match="'learner_backend': driver runs one learner"):
        config.resolve("smoke", overrides=["learner_backend=driver"], flags={"num_learners": 2})
    # All N·B lifetimes as one batch: the state a checkpoint holds.
    split = config.resolve("smoke", overrides=["lifetimes_per_learner=2"], flags={"num_learners": 2})
    assert split.core().num_lifetimes == 2 and split.global_core().num_lifetimes == 4
    assert split.global_core() == smoke.core()


def test_the_schema_file_is_the_dataclasses_schema():
    """`schema.json` is what the dataclasses say; regenerate with `python -m services.config.schema`."""
    from services.config import schema

    assert schema.load() == schema.schema_of(config.TrainJobConfig)
    assert schema.load_choices() == {k: list(v) for k, v in config.choices().items()}


def test_a_wrong_value_is_refused_before_jax_with_the_nearest():
    """`-o curriculum.score=unifrom` as `-o curriculum.scor=...` is: from the files, no JAX."""
    import subprocess
    import sys

    code = ("import sys; from services.config import layers, schema; from services.runtime.errors import UsageError\n"
            "try:\n schema.check(layers.job_data('smoke', None, ['curriculum.score=unifrom']))\n"
            "except UsageError as e:\n print(e)\n"
            "print('jax' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.splitlines()
    assert out[0].endswith("got 'unifrom'; did you mean 'uniform'?") and "curriculum.score" in out[0]
    assert out[1] == "False"


@pytest.mark.parametrize("override", [
    "nosuchkey=1", "curriculum.replay_prbo=0.3", "meta.num_envs=abc", "meta=3", "levels.lifetime_range=[1, 2, 3]",
    "curriculum.min_fill=yes", "levels.max_walls=4",
])
def test_the_schema_refuses_what_building_the_dataclasses_refuses(override):
    """The JAX-free check gives the same one-line error as the full build, for each kind of mistake."""
    from services.config import layers, schema

    data = layers.job_data(None, None, [override])
    with pytest.raises(UsageError) as fast:
        schema.check(data)
    with pytest.raises(UsageError) as full:
        config.from_dict(data)
    assert str(fast.value) == str(full.value)


def test_the_schema_passes_every_preset():
    from services.config import layers, schema

    for name in config.PRESETS:
        schema.check(layers.job_data(name))
