"""What several `groove` commands share: run directories, level names, η registration, and the
console (warnings, progress bars, a clean stop on Ctrl-C).

No command module imports another; what two of them need lives here (`tests/test_layout.py`).

Imports of JAX, Ray, MLflow and the training code sit in the functions that use them, so
that `groove --help` and a refused argument stay quick (`benchmarks/cli_latency.py`).
"""

from __future__ import annotations

import collections
import contextlib
import math
import signal
import sys
import threading
import time
from pathlib import Path

from services.runtime import paths
from services.runtime.errors import RuntimeFailure, UsageError

SEED_LIMIT = 2**32  # PRNGKey seeds are 32-bit here (x64 off)


def run_directory(ref: str, tracking_uri: str | None, flag: str) -> Path:
    """A run's checkpoint directory from ``ref``: the directory itself, a run id under the
    groove home, or a run id whose checkpoints live elsewhere (``--checkpoint-dir``), which
    its MLflow tag says."""
    from services import checkpoints

    try:
        return checkpoints.find_checkpoint_dir(ref, paths.checkpoint_root(), flag)
    except RuntimeFailure:
        if not looks_like_run_id(ref):
            raise
    from services import tracking

    uri = tracking_uri or paths.default_tracking_uri()
    client = tracking.connect(uri)
    try:
        tag = client.get_run(ref).data.tags.get("groove.checkpoint_dir")
    except Exception:
        raise RuntimeFailure(f"{flag} {ref}: no such run in {uri}, and no {paths.checkpoint_root() / ref}") from None
    if tag and Path(tag).is_dir():
        return Path(tag)
    raise RuntimeFailure(f"{flag} {ref}: the run's checkpoint directory {tag or '(none recorded)'} does not exist")


def looks_like_run_id(ref: str) -> bool:
    return len(ref) == 32 and all(c in "0123456789abcdef" for c in ref)


def run_tags(items, run_name: str | None, description: str | None) -> dict[str, str]:
    """The tags that ``--tag KEY=VALUE`` (``items``), ``--run-name`` and ``--description``
    put on a run (on a resumed run too); UsageError, before anything starts, for a
    malformed or reserved one."""
    tags = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise UsageError(f"--tag {item!r}: expected KEY=VALUE")
        if key.startswith(("mlflow.", "groove.")):
            raise UsageError(f"--tag {key}: keys under mlflow. and groove. are set by groove itself")
        tags[key] = value
    if run_name is not None:
        if not run_name.strip():
            raise UsageError("--run-name: empty")
        tags["mlflow.runName"] = run_name
    if description is not None:
        tags["mlflow.note.content"] = description
    return tags


def validated_steps(validation, levels: int | None = None, seeds: int | None = None):
    """``validated(step)`` for a `RunRegistrar`: a step's validation IQM and interval from
    the run's validation record (`services.retention.Validation`), None where it has none."""
    def validated(step: int) -> dict | None:
        if validation is None or step not in validation.scores:
            return None
        return {"iqm": validation.scores[step], "iqm_ci": validation.cis.get(step), "levels": levels, "seeds": seeds}

    return validated


def register_run(registrar, ckpt_dir: Path) -> list[tuple[str, str]]:
    """Register a run's best and last η (`services.tracking.registry.RunRegistrar`); ``[(alias, version)]``.
    What `groove train` does at the end of a run, and `groove sync` when the store was away then."""
    from services import metatest

    done = []
    for alias in ("best", "last"):
        src = metatest.load_checkpoint(ckpt_dir, "latest" if alias == "last" else alias)
        done.append((alias, registrar.register(alias, src.step, src.rule, src.eta, {"method": src.method})))
    return done


def resolve_level(name: str, seed: int | None):
    """``(level, seed)`` for a command-line level name; UsageError for anything else. A
    meta-test level (``maze_g1_007``, ``heldout_012``: `groove_core.evaluation.level_sets`)
    is fixed by its name, so it takes no seed (returned as None)."""
    from groove_core.envs.levels import HANDCRAFTED_SPECS, parse_level

    test_level = _metatest_level(name)
    if test_level is not None:
        if seed is not None:
            raise UsageError(f"level {name!r} is a fixed meta-test level; --seed does not apply to it")
        return test_level, None
    if name.startswith("random:"):
        text = name.split(":", 1)[1]
        try:
            own = int(text)
        except ValueError:
            raise UsageError(f"bad level {name!r}: expected random:SEED with an integer SEED") from None
        if seed is not None and seed != own:
            raise UsageError(f"level {name!r} carries its seed; --seed {seed} contradicts it")
        seed = own
    elif name != "random" and name not in HANDCRAFTED_SPECS:
        choices = ", ".join([*HANDCRAFTED_SPECS, "random", "random:SEED", "a meta-test level (maze_g1_007, "
                             "maze7_g1_007, openmaze_g1_007, maze150_g1_007, heldout_012)"])
        raise UsageError(f"unknown level {name!r}; choose from {choices}")
    seed = 0 if seed is None else seed
    if not 0 <= seed < SEED_LIMIT:
        raise UsageError(f"seed {seed} out of range: expected 0 <= seed < {SEED_LIMIT}")
    try:
        return parse_level(name, seed), seed
    except ValueError as e:
        raise UsageError(str(e)) from None


def _metatest_level(name: str):
    """The level of a Grid-World meta-test name (a maze or a held-out or validation level), or None."""
    from groove_core.evaluation import level_sets

    if level_sets.maze_parts(name) is None and level_sets.set_index(name) is None:
        return None
    return level_sets.gridworld_level(name)


# A progress bar on stderr that stays out of the way of stdout's JSON. It appears only once
# work has run for a couple of seconds, so quick commands (and most tests) print nothing extra.
def progress_bar(total: int, desc: str, unit: str = "update", delay: float = 2.0):
    from tqdm import tqdm  # lazily: `groove --help` stays quick

    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, delay=delay, dynamic_ncols=True, leave=False)


def show_warning(message, category, filename, lineno, file=None, line=None):
    print(f"groove: warning: {message}", file=sys.stderr, flush=True)


@contextlib.contextmanager
def interrupt_on_stop_signals():
    """Within it, Ctrl-C and SIGTERM (what `ray job stop` and a process manager send) raise
    KeyboardInterrupt, so the command stops through its own cleanup and says so in one line.
    Also where SIGINT came in ignored (a shell's background job hands SIG_IGN down, and
    Python keeps it), and where Ray's driver installed its SIGTERM handler (which dumps a
    stack and aborts)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, _raise_interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def install_stop_signals(stop: threading.Event, message: str):
    """First Ctrl-C (or SIGTERM, which `ray job stop` sends): set ``stop`` and print
    ``message``, so the command finishes its unit of work cleanly. A second one: abort at
    once. Returns the function that restores the previous handlers."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    signals = (signal.SIGINT, signal.SIGTERM)
    previous = {s: signal.getsignal(s) for s in signals}

    def handler(signum, frame):
        if stop.is_set():
            for s in signals:
                signal.signal(s, signal.default_int_handler)
            raise KeyboardInterrupt
        stop.set()
        print("\n" + message, file=sys.stderr, flush=True)

    for s in signals:
        signal.signal(s, handler)

    def restore():
        for s, h in previous.items():
            signal.signal(s, h)

    return restore


# -- `groove train`'s progress ----------------------------------------------------------
#
# * The science as running means over the lifetimes that ended recently (`WINDOW` of them),
#   weighted by how many ended each step: the A2C-normalised return and the regret. One
#   step's mean jumps with the few lifetimes that happen to end in it; before the first
#   lifetime ends the field is blank, never ``nan``.
# * The rate and the ETA from the steps after the first: the first holds the compilation and
#   the step-0 validation, and would put the ETA hours out.
# * On a terminal, a tqdm bar. Anywhere else (``ray job logs``, a batch scheduler's log
#   file), one plain line every ``every`` steps and at the end, instead of carriage-return
#   frames that arrive as one long line.

WINDOW = 64  # lifetimes behind each running mean


class RunningMean:
    """The mean over the last ``window`` items of (mean, count) batches, weighted by count."""

    def __init__(self, window: int = WINDOW):
        self.window = window
        self.batches: collections.deque = collections.deque()
        self.count = 0

    def add(self, mean: float, count: int) -> None:
        if count <= 0 or mean is None or not math.isfinite(mean):
            return
        self.batches.append((float(mean), int(count)))
        self.count += int(count)
        while self.batches and self.count - self.batches[0][1] >= self.window:
            self.count -= self.batches.popleft()[1]

    @property
    def value(self) -> float | None:
        if not self.batches:
            return None
        return sum(m * n for m, n in self.batches) / self.count


def _clock(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    return f"{h}:{rest // 60:02d}:{rest % 60:02d}" if h else f"{rest // 60}:{rest % 60:02d}"


class MetaTrainProgress:
    def __init__(self, total: int, initial: int, stream=None, every: int | None = None, now=time.monotonic):
        self.stream = stream if stream is not None else sys.stderr
        self.total, self.step, self.now = total, initial, now
        self.every = every or max(1, (total - initial) // 20)
        self.normalised, self.regret = RunningMean(), RunningMean()
        self.first_done_at: float | None = None  # the clock after the first step
        self.steps_since_first = 0
        isatty = getattr(self.stream, "isatty", None)
        self.bar = None
        if isatty is not None and isatty():
            from tqdm import tqdm  # lazily: `groove --help` stays quick

            self.bar = tqdm(total=total, initial=initial, desc="meta-train", unit="step", file=self.stream,
                            dynamic_ncols=True, mininterval=1.0,
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]")

    def update(self, report) -> None:
        m = report.metrics
        ended = int(m.get("lifetime/reported", m.get("lifetime/ended", 0)) or 0)
        self.normalised.add(m.get("lifetime/a2c_normalized_return"), ended)
        self.regret.add(m.get("lifetime/regret"), ended)
        self.step += 1
        t = self.now()
        if self.first_done_at is None:
            self.first_done_at = t
        else:
            self.steps_since_first += 1
        if self.bar is not None:
            self.bar.set_postfix_str(self.fields(t), refresh=False)
            self.bar.update(1)
        elif self.step % self.every == 0 or self.step >= self.total:
            print(f"meta-step {self.step}/{self.total}  {self.fields(t)}", file=self.stream, flush=True)

    def fields(self, t: float) -> str:
        parts = []
        if self.steps_since_first:
            rate = self.steps_since_first / max(t - self.first_done_at, 1e-9)
            parts.append(f"{rate:.2f} steps/s" if rate >= 1 else f"{1 / rate:.2f} s/step")
            parts.append(f"ETA {_clock((self.total - self.step) / rate)}")
        for name, mean in (("A2C-normalised return", self.normalised), ("regret", self.regret)):
            parts.append(f"{name} {mean.value:.3f}" if mean.value is not None else f"{name} —")
        return ", ".join(parts)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
