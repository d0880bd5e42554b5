"""The configuration of a meta-training job: the core's `MetaTrainConfig` plus service fields.

A job's config is built in layers, each a nested dict merged over the one before:

    TrainJobConfig defaults  <  preset YAML (``--preset``, default ``cpu``)
                             <  ``--config FILE``  <  ``-o key=value`` overrides
                             <  the dedicated flags (``--num-learners``, ``--max-steps`` …)

(`services.config.layers`) and then validated as a whole, before Ray, MLflow or JAX do
anything: an unknown key, a wrongly typed value or an impossible value is a `UsageError`
naming the key (exit 2). `groove train` checks keys and types against
`services.config.schema` first, before this module (and with it JAX) is imported.
The core's own checks (``LevelDistribution.validate``, ``LevelSampler.__post_init__``)
are run too and their ValueErrors re-raised as UsageErrors naming the section.

The core fields stay at the top level (``-o curriculum.replay_prob=0.3``,
``-o meta.num_envs=16``), so a resolved config reads like the core's own.

Learners and lifetimes. ``num_lifetimes`` is the batch of one learner by default, and
``num_learners`` N runs N such batches (data-parallel: N × ``num_lifetimes`` in all, the
paper's scaling). Setting ``lifetimes_per_learner`` B instead splits a fixed total:
``num_lifetimes`` is then the total, and must equal N × B.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import yaml

from groove_core.curriculum.plr import RANK_AMONG
from groove_core.curriculum.scores import SCORE_FUNCTIONS
from groove_core.metatrain import MetaTrainConfig
from services.config import layers
from services.config import typed as typed_config
from services.config.layers import file_dict, preset_dict  # noqa: F401  (re-exported)
from services.config.presets import DEFAULT_PRESET, PRESETS  # noqa: F401  (re-exported)
from services.runtime.errors import UsageError

LEARNER_DEVICES = ("auto", "cpu", "gpu")
LEARNER_BACKENDS = ("auto", "driver", "ray")


@dataclasses.dataclass(frozen=True)
class TrainJobConfig(MetaTrainConfig):
    """Every field of `MetaTrainConfig`, plus how the service runs it."""

    num_learners: int = 1
    lifetimes_per_learner: int | None = None  # None: each learner runs num_lifetimes
    # "auto": one GPU per learner when the cluster has GPUs, CPUs otherwise.
    learner_device: str = "auto"
    # Where the lifetimes live: "driver" (the core's single-process loop, one learner),
    # "ray" (Learner actors), or "auto": the driver for one CPU learner, Ray otherwise.
    learner_backend: str = "auto"
    # Scorer actors training antagonists beside the learners (Ray learners only; with
    # the driver's loop they are trained in-process). More of them when levels end
    # faster than one can train their antagonists (`scorer/waits` in the metrics).
    num_scorers: int = 1
    # Learners that share a node (a server) add their gradients there first, so the
    # coordinator receives one meta-gradient per server instead of one per learner
    # (the same mean: sums and row counts are added). Nodes other than the driver's only.
    # Off by default: on the one-machine cluster of docs/cluster.md it cut the bytes 8x
    # but made the step slower; turn it on where the coordinator's link is the limit.
    reduce_per_node: bool = False
    max_steps: int = 1000  # meta-steps in the whole run (a resumed run counts from 0)
    checkpoint_every: int = 50  # meta-steps between checkpoints (also at 0, the end, Ctrl-C)
    checkpoints_to_keep: int = 3
    log_every: int = 1  # meta-steps per MLflow metrics row (metrics averaged over them)
    top_levels: int = 4  # highest-score buffer levels rendered as PNG artifacts
    # The meta-test hook: at step 0 and every `metatest_every` meta-steps (0: never; a
    # multiple of `checkpoint_every`) a Grid-World meta-test of the current η on
    # `metatest_levels` *validation* levels of the run's own level distribution ×
    # `metatest_seeds` agent seeds, `metatest_updates` agent updates each (None: each
    # level's lifetime). Its IQM chooses the run's best checkpoint.
    metatest_every: int = 0
    metatest_levels: int = 8
    metatest_seeds: int = 2
    metatest_updates: int | None = None
    experiment: str = "groove"
    # At the end of a run, how long to wait for a tracking store that does not answer
    # before leaving what it is owed in the run's spool (`groove sync` sends it later).
    tracking_wait_s: float = 300.0
    # Seconds between samples of the driver machine's CPU, memory and GPU use (MLflow's
    # system metrics); 0: none.
    system_metrics_every_s: float = 10.0
    # The MLflow registered model the run's best and latest η are registered under, with
    # the aliases best and latest ("": none).
    registry_model: str = "groove-eta"
    # How long the run waits for Ray to create a learner it asked for (a replacement, or one
    # of the start) before it gives that learner's rows to a holder instead and says so.
    pending_actor_timeout_s: float = 90.0

    # -- derived ---------------------------------------------------------------------

    def core(self) -> MetaTrainConfig:
        """The core config of *one learner's* batch (what `MetaTrainer` runs)."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(MetaTrainConfig)}
        fields["num_lifetimes"] = self.per_learner
        return MetaTrainConfig(**fields)

    def global_core(self) -> MetaTrainConfig:
        """The core config of *all* lifetimes as one batch: a run of N learners × B is, up to
        the float error of averaging, the single-process run of N·B lifetimes."""
        return dataclasses.replace(self.core(), num_lifetimes=self.total_lifetimes)

    @property
    def per_learner(self) -> int:
        return self.num_lifetimes if self.lifetimes_per_learner is None else self.lifetimes_per_learner

    @property
    def total_lifetimes(self) -> int:
        return self.num_learners * self.per_learner


_SERVICE_FIELDS = tuple(
    f.name for f in dataclasses.fields(TrainJobConfig) if f.name not in {g.name for g in dataclasses.fields(MetaTrainConfig)}
)
# Fields that may change when a run is resumed: they do not change what it computes.
RESUMABLE_FIELDS = (
    "max_steps", "checkpoint_every", "checkpoints_to_keep", "log_every", "top_levels", "num_scorers",
    "metatest_every", "metatest_levels", "metatest_seeds", "metatest_updates", "tracking_wait_s",
    "system_metrics_every_s", "registry_model", "pending_actor_timeout_s",
)


# -- loading: the layers, JAX-free, are `services.config.layers` ---------------------------


def resolve(
    preset: str | None = None,
    config_file: str | Path | None = None,
    overrides: list[str] = (),
    flags: dict[str, Any] | None = None,
) -> TrainJobConfig:
    """Build and validate a job config from its layers (see the module docstring)."""
    return from_dict(layers.job_data(preset, config_file, overrides, flags))


def from_dict(data: dict) -> TrainJobConfig:
    cfg = typed_config.build(TrainJobConfig, data)
    validate(cfg)
    return cfg


def to_dict(cfg: TrainJobConfig) -> dict:
    return typed_config.to_dict(cfg)


def to_yaml(cfg: TrainJobConfig) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def flat_params(cfg: TrainJobConfig) -> dict[str, str]:
    """The resolved config as flat ``dotted.key: str`` pairs (MLflow params)."""
    return {k: _param_str(v) for k, v in typed_config.flatten(to_dict(cfg)).items()}


def _param_str(v) -> str:
    return "null" if v is None else str(v).lower() if isinstance(v, bool) else str(v)


# -- validation ------------------------------------------------------------------------


def _positive(cfg, key: str) -> None:
    value = _get(cfg, key)
    if value is not None and value < 1:
        raise UsageError(f"config key {key!r} must be >= 1, got {value!r}")


def _get(cfg, key: str):
    obj = cfg
    for part in key.split("."):
        obj = getattr(obj, part)
    return obj


def _in_range(cfg, key: str, lo: float, hi: float, lo_open=False, hi_open=False) -> None:
    v = _get(cfg, key)
    ok = math.isfinite(v) and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
    if not ok:
        interval = f"{'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
        raise UsageError(f"config key {key!r} must be in {interval}, got {v!r}")


def choices() -> dict[str, tuple[str, ...]]:
    """The keys whose value is one of a list, and the list (`schema` writes it to its file, so
    that a wrong value is refused, with the nearest, before JAX is imported)."""
    return {"curriculum.score": tuple(SCORE_FUNCTIONS), "curriculum.rank_among": tuple(RANK_AMONG),
            "antagonist.algo": ("a2c", "ppo"), "lpg.cell": ("lstm", "gru"), "lpg.optimizer": ("sgd", "adam"),
            "learner_device": tuple(LEARNER_DEVICES), "learner_backend": tuple(LEARNER_BACKENDS)}


def _choice(cfg, key: str, allowed) -> None:
    typed_config.choice(_get(cfg, key), allowed, key)


def validate(cfg: TrainJobConfig) -> None:
    """Reject impossible values, naming the key; the checks need no cluster (see
    `check_cluster` for those that do)."""
    for key in (
        "num_lifetimes",
        "eval_episodes",
        "meta.num_inner_updates",
        "meta.rollout_len",
        "meta.num_envs",
        "meta.lifetime_minibatch",
        "lpg.hidden",
        "lpg.y_dim",
        "lpg.embed_width",
        "curriculum.capacity",
        "antagonist.seeds",
        "antagonist.max_seeds",
        "num_learners",
        "lifetimes_per_learner",
        "num_scorers",
        "max_steps",
        "checkpoint_every",
        "checkpoints_to_keep",
        "log_every",
    ):
        _positive(cfg, key)
    if not 0 <= cfg.seed < 2**32:
        raise UsageError(f"config key 'seed' must be in [0, 2**32), got {cfg.seed}")
    if cfg.top_levels < 0:
        raise UsageError(f"config key 'top_levels' must be >= 0, got {cfg.top_levels}")
    if cfg.system_metrics_every_s < 0:
        raise UsageError(f"config key 'system_metrics_every_s' must be >= 0, got {cfg.system_metrics_every_s}")
    if cfg.pending_actor_timeout_s <= 0:
        raise UsageError(f"config key 'pending_actor_timeout_s' must be > 0, got {cfg.pending_actor_timeout_s}")
    if cfg.tracking_wait_s < 0:
        raise UsageError(f"config key 'tracking_wait_s' must be >= 0, got {cfg.tracking_wait_s}")
    if cfg.metatest_every < 0:
        raise UsageError(f"config key 'metatest_every' must be >= 0, got {cfg.metatest_every}")
    if cfg.metatest_every % cfg.checkpoint_every:
        raise UsageError(
            f"config key 'metatest_every' {cfg.metatest_every} must be a multiple of 'checkpoint_every' "
            f"{cfg.checkpoint_every}: every validated η must be a checkpoint to keep"
        )
    for key in ("metatest_levels", "metatest_seeds", "metatest_updates"):
        _positive(cfg, key)
    for key in ("meta_lr", "meta.critic_lr", "lpg.policy_lr", "lpg.y_lr"):
        _in_range(cfg, key, 0.0, math.inf, lo_open=True, hi_open=True)
    for key in ("meta_clip", "meta.critic_clip", "lpg.clip"):
        if _get(cfg, key) is not None:
            _in_range(cfg, key, 0.0, math.inf, lo_open=True, hi_open=True)
    for key in ("meta.gamma", "meta.gae_lambda", "lpg.gamma", "curriculum.replay_prob", "curriculum.staleness_coef"):
        _in_range(cfg, key, 0.0, 1.0)
    for key in ("meta.beta0", "meta.beta1", "meta.beta2", "meta.beta3", "lpg.alpha_y"):
        _in_range(cfg, key, 0.0, math.inf, hi_open=True)
    allowed = choices()
    for key in ("curriculum.score", "curriculum.rank_among", "antagonist.algo"):
        _choice(cfg, key, allowed[key])
    if cfg.antagonist.max_seeds < cfg.antagonist.seeds:
        raise UsageError(
            f"config key 'antagonist.max_seeds' {cfg.antagonist.max_seeds} is below 'antagonist.seeds' {cfg.antagonist.seeds}"
        )
    if cfg.curriculum.min_fill is not None:
        _in_range(cfg, "curriculum.min_fill", 0.0, 1.0)
    for key in ("lpg.cell", "lpg.optimizer", "learner_device", "learner_backend"):
        _choice(cfg, key, allowed[key])
    if cfg.learner_backend == "driver" and cfg.num_learners != 1:
        raise UsageError(f"config key 'learner_backend': driver runs one learner, num_learners is {cfg.num_learners}")
    if not cfg.experiment.strip():
        raise UsageError("config key 'experiment' must not be empty")

    if cfg.lifetimes_per_learner is not None and cfg.num_lifetimes != cfg.num_learners * cfg.lifetimes_per_learner:
        raise UsageError(
            f"config key 'lifetimes_per_learner' {cfg.lifetimes_per_learner} splits num_lifetimes "
            f"{cfg.num_lifetimes} over num_learners {cfg.num_learners}: needs "
            f"num_lifetimes = num_learners x lifetimes_per_learner"
        )
    chunk = cfg.meta.lifetime_minibatch
    if chunk is not None and cfg.per_learner % chunk:
        raise UsageError(
            f"config key 'meta.lifetime_minibatch' {chunk} must divide the lifetimes per learner {cfg.per_learner}"
        )

    # The core's own checks, said as config errors naming the section.
    try:
        cfg.levels.validate()
    except ValueError as e:
        raise UsageError(f"config section 'levels': {e}") from None
    try:
        cfg.curriculum.sampler(cfg.total_lifetimes)
    except ValueError as e:
        raise UsageError(f"config section 'curriculum': {e}") from None


def check_cluster(cfg: TrainJobConfig, cluster_gpus: float) -> bool:
    """Whether learners take a GPU each on a cluster with ``cluster_gpus`` GPUs;
    a UsageError when the config asks for more GPU learners than there are GPUs."""
    want_gpu = cfg.learner_device == "gpu" or (cfg.learner_device == "auto" and cluster_gpus > 0)
    if not want_gpu:
        return False
    if cfg.num_learners > cluster_gpus:
        hint = " (set learner_device=cpu to run them on CPUs)" if cfg.learner_device == "auto" else ""
        raise UsageError(
            f"config key 'num_learners': {cfg.num_learners} GPU learners but the cluster has "
            f"{cluster_gpus:g} GPUs{hint}"
        )
    return True


def use_ray_learners(cfg: TrainJobConfig, use_gpu: bool) -> bool:
    if cfg.learner_backend != "auto":
        return cfg.learner_backend == "ray"
    return cfg.num_learners > 1 or use_gpu


def check_resume(saved: TrainJobConfig, wanted: TrainJobConfig) -> None:
    """A resumed run may change only `RESUMABLE_FIELDS`; anything else would not continue it."""
    a, b = typed_config.flatten(to_dict(saved)), typed_config.flatten(to_dict(wanted))
    for key in a:
        if a[key] != b[key] and key not in RESUMABLE_FIELDS:
            raise UsageError(
                f"config key {key!r} cannot change on --resume (checkpoint has {a[key]!r}, asked {b[key]!r})"
            )
