"""A campaign's plan: a YAML file that says, before any run starts, what will be trained, how it
is scored, and which test decides the question.

    campaign: l1-vs-groove           # the name `groove campaign run|status|report` take
    preset: cpu                      # every arm's base configuration
    overrides: {log_every: 1}        # config keys every arm shares
    arms:                            # name -> the config keys that make the arm
      l1: {curriculum.score: l1_value_loss}
      groove: {curriculum.score: algorithmic_regret}
    seeds: 8-13                      # or a list; an arm may name its own (`seeds: 3-5` among its keys)
    checkpoint: best                 # best (highest validation IQM) or last
    sets:                            # name -> levels and budget of a scoring set
      mazes_g2: {levels: "maze_g2:64", agent_seeds: 2}
    primary: {a: l1, b: groove, set: mazes_g2, normalisation: optimal, alternative: greater, alpha: 0.05}
    secondary: [...]                 # comparisons reported with `multiplicity` applied
    exploratory: [...]               # reported, labelled, uncorrected
    smallest_effect: 0.15            # of the primary statistic; the power is stated at it
    spread: 0.09                     # SD of the per-run statistic over seeds (or spread_from: CAMPAIGN)
    rules: {retries: 1, exclusions: none, incomplete: incomplete}
    external:                        # η trained elsewhere, scored on the same sets as extra arms
      groove_first: [path/to/eta_best.groove, ...]
    preregistered: false             # only for a plan written after its runs (a report, never `register`)

Validation needs no JAX: a wrong key or value is one line naming its path, with the nearest
valid name, as the run config's own check says it (exit 2). The arms' config keys are checked
against the run config's schema, and the score names against the list the run config accepts.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import re
from pathlib import Path
from typing import Any

import yaml

from services.config import layers, schema
from services.config.presets import PRESETS
from services.runtime.errors import UsageError

# The score functions `curriculum.score` accepts (groove_core.curriculum.scores.SCORE_FUNCTIONS;
# a test keeps the two equal: importing the core here would cost the plan check JAX's start-up).
SCORE_NAMES = ("algorithmic_regret", "optimal_regret", "positive_value_loss", "l1_value_loss", "uniform")
CHECKPOINTS = ("best", "last")
NORMALISATIONS = ("optimal", "a2c")
ALTERNATIVES = ("greater", "less", "two-sided")
STATISTICS = ("iqm", "mean")
TESTS = ("permutation",)
MULTIPLICITY = ("none", "bonferroni", "holm")
EXCLUSIONS = ("none",)
SUITES = ("gridworld", "minatar")
NAME = re.compile(r"^[a-z0-9][a-z0-9_.-]{0,63}$")

TOP_KEYS = {"campaign", "description", "preset", "overrides", "arms", "seeds", "checkpoint", "sets", "primary",
            "secondary", "exploratory", "multiplicity", "smallest_effect", "spread", "spread_from", "rules",
            "external", "preregistered"}
SET_KEYS = {"levels", "suite", "agent_seeds", "baseline_seeds", "eval_episodes", "updates"}
COMPARISON_KEYS = {"a", "b", "set", "normalisation", "statistic", "test", "alternative", "alpha", "checkpoint"}
RULE_KEYS = {"retries", "exclusions", "incomplete"}


@dataclasses.dataclass(frozen=True)
class ScoringSet:
    name: str
    levels: str  # "maze_g2:64", "heldout:64", "dense,sparse", "breakout"
    suite: str = "gridworld"
    agent_seeds: int = 2
    baseline_seeds: int = 2
    eval_episodes: int = 64
    updates: int | None = None  # None: each level's own lifetime

    def metatest_args(self) -> list[str]:
        """`groove metatest` arguments that score this set."""
        args = ["--suite", self.suite, "--seeds", str(self.agent_seeds), "--baseline-seeds", str(self.baseline_seeds),
                "--eval-episodes", str(self.eval_episodes)]
        kind, _, count = self.levels.partition(":")
        if kind == "heldout":
            args += ["--envs", "heldout", "--heldout", count or "64"]
        else:
            args += ["--envs", self.levels]
        if self.updates is not None:
            args += ["--updates", str(self.updates)]
        return args


@dataclasses.dataclass(frozen=True)
class Comparison:
    a: str
    b: str
    set: str
    normalisation: str = "optimal"
    statistic: str = "iqm"
    test: str = "permutation"
    alternative: str = "greater"
    alpha: float = 0.05
    checkpoint: str | None = None  # None: the plan's rule

    @property
    def label(self) -> str:
        ck = f", {self.checkpoint}" if self.checkpoint else ""
        return f"{self.a} vs {self.b} on {self.set} ({self.normalisation}{ck}, {self.alternative})"


@dataclasses.dataclass(frozen=True)
class Rules:
    retries: int = 1  # a failed run is submitted again (resumed from its checkpoint) this many times
    exclusions: str = "none"  # none: a run that collapses is kept and reported
    incomplete: str = "incomplete"  # the outcome's name while a planned run of either arm is missing


@dataclasses.dataclass(frozen=True)
class Plan:
    name: str
    preset: str
    overrides: dict[str, Any]
    arms: dict[str, dict[str, Any]]
    seeds: tuple[int, ...]
    checkpoint: str
    sets: dict[str, ScoringSet]
    primary: Comparison
    secondary: tuple[Comparison, ...]
    exploratory: tuple[Comparison, ...]
    multiplicity: str
    smallest_effect: float
    spread: float | None
    spread_from: str | None
    rules: Rules
    external: dict[str, tuple[str, ...]]
    description: str = ""
    arm_seeds: dict[str, tuple[int, ...]] = dataclasses.field(default_factory=dict)
    # False: the plan describes runs that were trained before it was written (a study from
    # before campaigns): its report states p but calls nothing confirmed or refuted
    preregistered: bool = True

    def seeds_of(self, arm: str) -> tuple[int, ...]:
        """The seeds an arm trains: its own where it names them, else the campaign's."""
        return self.arm_seeds.get(arm, self.seeds)

    def arm_overrides(self, arm: str) -> list[str]:
        """``key=value`` overrides of one arm's runs (the shared ones, then the arm's)."""
        merged = {**self.overrides, **self.arms[arm]}
        return [f"{k}={_yaml_scalar(v)}" for k, v in merged.items()]

    @property
    def runs(self) -> list[tuple[str, int]]:
        """Every (arm, seed), arms interleaved seed by seed: a campaign cut short stays balanced."""
        every = sorted({s for arm in self.arms for s in self.seeds_of(arm)})
        return [(arm, seed) for seed in every for arm in self.arms if seed in self.seeds_of(arm)]

    @property
    def scores_needed(self) -> list[tuple[str, str]]:
        """``(set, checkpoint)`` pairs each trained run is scored on: every set with the plan's
        checkpoint rule, and any other checkpoint a comparison names on its set."""
        out = [(s, self.checkpoint) for s in self.sets]
        for _, c in self.comparisons:
            if c.checkpoint and (c.set, c.checkpoint) not in out:
                out.append((c.set, c.checkpoint))
        return out

    @property
    def external_runs(self) -> list[tuple[str, int]]:
        """``(arm, index)`` of every external η file."""
        return [(arm, i) for arm, files in self.external.items() for i in range(len(files))]

    @property
    def comparisons(self) -> list[tuple[str, Comparison]]:
        return ([("primary", self.primary)] + [("secondary", c) for c in self.secondary]
                + [("exploratory", c) for c in self.exploratory])


def _yaml_scalar(v) -> str:
    text = yaml.safe_dump(v, default_flow_style=True).strip()
    return text.removesuffix("\n...").removesuffix("...").strip()


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def load(path: str | Path) -> Plan:
    """The plan in ``path``, validated; UsageError (one line, the key's path) otherwise."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"plan {path}: no such file") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark is not None else ""
        raise UsageError(f"plan {path}: not valid YAML{where}") from None
    try:
        return parse(data)
    except UsageError as e:
        raise UsageError(f"plan {path}: {e}") from None


def parse(data: Any) -> Plan:
    if not isinstance(data, dict):
        raise UsageError("a plan is a mapping of keys (campaign, preset, arms, seeds, sets, primary, ...)")
    _known(data, TOP_KEYS, "")
    for key in ("campaign", "arms", "seeds", "sets", "primary", "smallest_effect"):
        if key not in data:
            raise UsageError(f"key {key!r} is required")
    name = str(data["campaign"])
    if not NAME.match(name):
        raise UsageError(f"campaign: {name!r} is not a name (lower-case letters, digits, - _ .)")
    preset = _choice(data.get("preset", "cpu"), PRESETS, "preset")
    overrides = _mapping(data.get("overrides") or {}, "overrides")
    arms_in = _mapping(data["arms"], "arms")
    if len(arms_in) < 2 and not data.get("external"):
        raise UsageError("arms: a campaign compares at least two arms (or one arm and an external one)")
    arms, arm_seeds = {}, {}
    for arm, keys in arms_in.items():
        if not NAME.match(str(arm)):
            raise UsageError(f"arms: {arm!r} is not a name (lower-case letters, digits, - _ .)")
        keys = dict(_mapping(keys or {}, f"arms.{arm}"))
        if "seeds" in keys:  # not a config key: the arm's own seeds (an arm added to finished ones)
            arm_seeds[str(arm)] = _seeds(keys.pop("seeds"), f"arms.{arm}.seeds")
        arms[str(arm)] = keys
        _check_run_config(preset, {**overrides, **arms[str(arm)]}, f"arms.{arm}")
    seeds = _seeds(data["seeds"])
    sets = {str(n): _set(str(n), s) for n, s in _mapping(data["sets"], "sets").items()}
    external = {}
    for arm, files in _mapping(data.get("external") or {}, "external").items():
        if arm in arms:
            raise UsageError(f"external.{arm}: already an arm trained by this campaign")
        if not isinstance(files, list) or not files or not all(isinstance(f, str) for f in files):
            raise UsageError(f"external.{arm}: a list of η files (paths relative to the repository)")
        if any(Path(f).is_absolute() for f in files):
            raise UsageError(f"external.{arm}: paths are relative to the repository, not one machine's")
        external[str(arm)] = tuple(files)
    names = set(arms) | set(external)
    checkpoint = _choice(data.get("checkpoint", "best"), CHECKPOINTS, "checkpoint")
    primary = _comparison(data["primary"], "primary", names, sets)
    secondary = tuple(_comparison(c, f"secondary[{i}]", names, sets) for i, c in enumerate(_list(data, "secondary")))
    exploratory = tuple(_comparison(c, f"exploratory[{i}]", names, sets)
                        for i, c in enumerate(_list(data, "exploratory")))
    if primary.a not in arms or primary.b not in arms:
        raise UsageError("primary: both arms must be trained by this campaign (external η are secondary)")
    effect = _number(data["smallest_effect"], "smallest_effect", positive=True)
    spread = data.get("spread")
    spread_from = data.get("spread_from")
    if spread is None and spread_from is None:
        raise UsageError("spread: the SD of the per-run statistic over seeds (or spread_from: a finished campaign) "
                         "is needed to state the power")
    rules_in = _mapping(data.get("rules") or {}, "rules")
    _known(rules_in, RULE_KEYS, "rules.")
    rules = Rules(retries=_integer(rules_in.get("retries", 1), "rules.retries", minimum=0),
                  exclusions=_choice(rules_in.get("exclusions", "none"), EXCLUSIONS, "rules.exclusions"),
                  incomplete=str(rules_in.get("incomplete", "incomplete")))
    return Plan(name=name, preset=preset, overrides=overrides, arms=arms, seeds=seeds, checkpoint=checkpoint,
                sets=sets, primary=primary, secondary=secondary, exploratory=exploratory,
                multiplicity=_choice(data.get("multiplicity", "holm"), MULTIPLICITY, "multiplicity"),
                smallest_effect=effect,
                spread=None if spread is None else _number(spread, "spread", positive=True),
                spread_from=None if spread_from is None else str(spread_from), rules=rules, external=external,
                description=str(data.get("description", "")), arm_seeds=arm_seeds,
                preregistered=_boolean(data.get("preregistered", True), "preregistered"))


# -- pieces ---------------------------------------------------------------------------------


def _known(data: dict, keys: set[str], prefix: str) -> None:
    unknown = sorted(set(map(str, data)) - keys)
    if unknown:
        close = difflib.get_close_matches(unknown[0], sorted(keys), n=1, cutoff=0.6)
        hint = f"; did you mean {prefix + close[0]!r}?" if close else f"; known: {', '.join(sorted(keys))}"
        raise UsageError(f"unknown key {prefix + unknown[0]!r}{hint}")


def _choice(value, choices, key: str) -> str:
    if value not in choices:
        close = difflib.get_close_matches(str(value), list(choices), n=1, cutoff=0.6)
        hint = f"; did you mean {close[0]!r}?" if close else f" (choose from {', '.join(choices)})"
        raise UsageError(f"{key}: {value!r} is not a choice{hint}")
    return str(value)


def _mapping(value, key: str) -> dict:
    if not isinstance(value, dict):
        raise UsageError(f"{key}: must be a mapping")
    return {str(k): v for k, v in value.items()}


def _list(data: dict, key: str) -> list:
    value = data.get(key) or []
    if not isinstance(value, list):
        raise UsageError(f"{key}: must be a list of comparisons")
    return value


def _number(value, key: str, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise UsageError(f"{key}: {value!r} is not a number")
    if positive and not value > 0:
        raise UsageError(f"{key}: must be above 0")
    return float(value)


def _integer(value, key: str, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise UsageError(f"{key}: {value!r} must be a whole number of at least {minimum}")
    return value


def _boolean(value, where: str) -> bool:
    if not isinstance(value, bool):
        raise UsageError(f"{where}: {value!r}: true or false")
    return value


def _seeds(value, where: str = "seeds") -> tuple[int, ...]:
    if isinstance(value, str) and re.fullmatch(r"\d+-\d+", value.strip()):
        lo, hi = map(int, value.split("-"))
        seeds = tuple(range(lo, hi + 1))
    elif isinstance(value, list) and all(isinstance(s, int) and not isinstance(s, bool) for s in value):
        seeds = tuple(value)
    else:
        raise UsageError(f"{where}: {value!r}: a range 'LO-HI' or a list of whole numbers")
    if len(seeds) < 2 or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise UsageError(f"{where}: {value!r}: at least two distinct seeds, none negative (one run per arm tests nothing)")
    return seeds


def _set(name: str, data) -> ScoringSet:
    data = _mapping(data, f"sets.{name}")
    _known(data, SET_KEYS, f"sets.{name}.")
    if "levels" not in data:
        raise UsageError(f"sets.{name}.levels is required (e.g. 'maze_g2:64', 'heldout:64')")
    levels = str(data["levels"])
    kind, sep, count = levels.partition(":")
    if sep and not count.isdigit():
        raise UsageError(f"sets.{name}.levels: {levels!r}: the count after ':' is a whole number")
    updates = data.get("updates")
    return ScoringSet(name=name, levels=levels, suite=_choice(data.get("suite", "gridworld"), SUITES, f"sets.{name}.suite"),
                      agent_seeds=_integer(data.get("agent_seeds", 2), f"sets.{name}.agent_seeds"),
                      baseline_seeds=_integer(data.get("baseline_seeds", 2), f"sets.{name}.baseline_seeds"),
                      eval_episodes=_integer(data.get("eval_episodes", 64), f"sets.{name}.eval_episodes"),
                      updates=None if updates is None else _integer(updates, f"sets.{name}.updates"))


def _comparison(data, key: str, arms: set[str], sets: dict) -> Comparison:
    data = _mapping(data, key)
    _known(data, COMPARISON_KEYS, f"{key}.")
    for k in ("a", "b", "set"):
        if k not in data:
            raise UsageError(f"{key}.{k} is required")
    a, b = (_choice(str(data[k]), sorted(arms), f"{key}.{k}") for k in ("a", "b"))
    if a == b:
        raise UsageError(f"{key}: compares {a!r} with itself")
    alpha = _number(data.get("alpha", 0.05), f"{key}.alpha", positive=True)
    if alpha >= 1:
        raise UsageError(f"{key}.alpha: must be below 1")
    checkpoint = data.get("checkpoint")
    return Comparison(a=a, b=b, set=_choice(str(data["set"]), sorted(sets), f"{key}.set"),
                      normalisation=_choice(data.get("normalisation", "optimal"), NORMALISATIONS, f"{key}.normalisation"),
                      statistic=_choice(data.get("statistic", "iqm"), STATISTICS, f"{key}.statistic"),
                      test=_choice(data.get("test", "permutation"), TESTS, f"{key}.test"),
                      alternative=_choice(data.get("alternative", "greater"), ALTERNATIVES, f"{key}.alternative"),
                      alpha=alpha,
                      checkpoint=None if checkpoint is None else _choice(checkpoint, CHECKPOINTS, f"{key}.checkpoint"))


def _check_run_config(preset: str, keys: dict, where: str) -> None:
    """An arm's config keys as `groove train -o` would take them: known keys, right types, and a
    known score (with the nearest names), all without JAX."""
    overrides = [f"{k}={_yaml_scalar(v)}" for k, v in keys.items()]
    try:
        data = layers.job_data(preset, None, overrides)
        schema.check(data)
    except UsageError as e:
        raise UsageError(f"{where}: {e}") from None
    score = (data.get("curriculum") or {}).get("score")
    if score is not None and score not in SCORE_NAMES:
        _choice(score, SCORE_NAMES, f"{where}: curriculum.score")
    if "seed" in keys:
        raise UsageError(f"{where}: seed is the campaign's (the 'seeds' key), not an arm's")
