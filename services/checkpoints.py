"""Orbax checkpoints of a whole meta-training state, with a format version and a checksum.

A checkpoint holds two items:
  ``state``  the `MetaTrainState` pytree: η, optimiser state, step, PLR buffer,
             antagonist cache, every lifetime (agents, envs, levels, ages), the PRNG key;
  ``meta``   JSON: format version, the resolved job config, the MLflow run id, the step,
             and a checksum of every state leaf.
That is everything a run is a function of, so restoring the latest checkpoint and
stepping on gives exactly what the uninterrupted run would have.

Saves are asynchronous (orbax copies the arrays to the host, then writes in a thread);
orbax writes into a temporary directory and renames it only when complete, so a process
killed mid-save, or a save that ran out of disk, leaves no half checkpoint behind: only a
``<step>.orbax-checkpoint-tmp`` directory, never listed, which the next writer removes.
Damage after that (a truncated or deleted file) is caught on restore — orbax refuses it
or the checksum disagrees — and the previous checkpoint is used, with a
`CheckpointWarning`.
"""

from __future__ import annotations

import hashlib
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from groove_core.metatrain import trainer_for
from services.runtime import disk
from services.runtime.errors import RuntimeFailure
from services.retention import Validation

# 2: the meta-step's phases (per-row keys by global row, the buffer's in-flight record,
# Lifetimes.full); a version-1 checkpoint is refused with one line.
# 3: the antagonist cache books the runs it asked for (``planned``) apart from those folded
# in, and the critic of LPG's meta-objective keeps the one optimiser step's state.
FORMAT_VERSION = 3


class FormatMismatch(ValueError):
    """A checkpoint written by a groove with another checkpoint format."""


class CheckpointWarning(UserWarning):
    """A checkpoint was unusable and an older one is used instead."""


@dataclass
class Restored:
    state: Any
    meta: dict
    step: int


def state_checksum(tree) -> str:
    """A digest of every leaf's dtype, shape and bytes, in tree order."""
    h = hashlib.blake2b(digest_size=16)
    for leaf in jax.tree.leaves(jax.device_get(tree)):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def abstract_state(job):
    """The `MetaTrainState` structure (shapes, dtypes) of a run of ``job`` (a
    `TrainJobConfig`), computing nothing: all N·B lifetimes, whatever the number of
    learners. Training, resuming, meta-testing and exporting η all restore with it."""
    return trainer_for(job.global_core()).abstract_state()


class Checkpointer:
    """One run's checkpoint directory (``<dir>/<step>/{state,meta}``); ``writer``: this is
    the run's one writing process (`groove train`, holding the tracker lock)."""

    def __init__(self, directory: str | Path, max_to_keep: int = 3, writer: bool = False):
        self.directory = Path(directory).expanduser().resolve()
        self.directory.mkdir(parents=True, exist_ok=True)
        self.max_to_keep = max_to_keep
        if writer:  # its saves' failures on a full disk come back to it, to say in one line
            disk.quiet_orbax_when_full()
        # Retention: the latest `max_to_keep`, the best validated step, and steps whose
        # validation score is still on its way (`services.retention`).
        self.validation = Validation(self.directory)
        self._manager = ocp.CheckpointManager(
            self.directory,
            # The run's one writer (its tracker lock says so) removes what a save that
            # failed left (``<step>.orbax-checkpoint-tmp``, never listed as a step: a full
            # disk, a kill mid-save); a reader must not, since it may be a live save.
            options=ocp.CheckpointManagerOptions(preservation_policy=self.validation.policy(max_to_keep), create=True,
                                                 cleanup_tmp_directories=writer),
        )
        self._verified: dict[int, str] = {}  # step -> checksum of copies `restore` checked

    def apply_retention(self) -> None:
        """Delete what the retention rule no longer keeps now (orbax applies it only when
        saving; a validation score that arrives after the last save would leave a
        checkpoint that is neither latest nor best)."""
        self._manager.wait_until_finished()
        steps = self.steps()
        keep = set(steps[-self.max_to_keep:]) | self.validation.keep.steps
        for step in steps:
            if step not in keep:
                self._manager.delete(step)

    def select(self, which: str | int = "latest") -> int:
        """The step ``which`` names: ``"latest"``, ``"best"`` (the best validated step,
        the latest while none is scored) or a step number; RuntimeFailure if absent."""
        steps = self.steps()
        if not steps:
            raise RuntimeFailure(f"no checkpoint in {self.directory}")
        if which == "latest":
            return steps[-1]
        if which == "best":
            best = self.validation.best_step()
            return best if best in steps else steps[-1]
        step = int(which)
        if step not in steps:
            raise RuntimeFailure(f"no checkpoint at step {step} in {self.directory} (have {', '.join(map(str, steps))})")
        return step

    def steps(self) -> list[int]:
        """Completed (finalised) checkpoints, oldest first."""
        self._manager.reload()
        return sorted(self._manager.all_steps())

    def save(self, state, meta: dict) -> int:
        """Start writing ``state`` at its own step; returns the step. ``meta`` gets the
        format version, step and checksum added."""
        step = int(state.step)
        meta = {**meta, "format_version": FORMAT_VERSION, "step": step, "checksum": state_checksum(state)}
        if step in self._manager.all_steps():
            # A resumed run that stops again at once re-saves its starting step: keep a
            # copy that `restore` verified to hold this very state; replace anything else
            # (a copy passed over as damaged, or one never checked).
            if self._verified.get(step) == meta["checksum"]:
                return step
            self._manager.delete(step)
        self._manager.save(
            step,
            args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
            force=True,
        )
        return step

    def wait(self) -> None:
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()

    def _read_meta(self, step: int) -> dict:
        meta = self._manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta
        version = meta.get("format_version")
        if version != FORMAT_VERSION:
            raise FormatMismatch(f"format version {version!r}, this groove reads {FORMAT_VERSION}")
        if meta.get("step") != step:
            raise ValueError(f"meta says step {meta.get('step')!r}")
        return meta

    def latest_meta(self) -> dict:
        """The meta of the newest checkpoint whose meta reads; RuntimeFailure if none."""
        return self._first_good(lambda step: self._read_meta(step))[1]

    def restore(self, abstract, max_step: int | None = None, step: int | None = None) -> Restored:
        """The newest intact checkpoint (at or below ``max_step``; exactly ``step`` when
        given), restored into the structure of ``abstract`` (`abstract_state(job)`), so
        every leaf keeps its dtype and the pytree its classes."""

        def load(step):
            meta = self._read_meta(step)
            items = self._manager.restore(
                step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract))
            )
            state = items.state
            if state_checksum(state) != meta.get("checksum"):
                raise ValueError("state does not match its checksum")
            if int(state.step) != step:
                raise ValueError(f"state says step {int(state.step)}")
            return state, meta

        if step is not None:
            try:
                state, meta = load(step)
            except FormatMismatch as e:
                raise RuntimeFailure(f"checkpoint {step} in {self.directory} was written by another version of groove ({e})") from None
            except Exception as e:  # damaged: no silent fallback to another step that was not asked for
                reason = " ".join(str(e).split())[:200] or type(e).__name__
                raise RuntimeFailure(f"checkpoint {step} in {self.directory} is unusable ({reason})") from None
        else:
            step, (state, meta) = self._first_good(load, max_step)
        self._verified[step] = meta["checksum"]
        return Restored(state=state, meta=meta, step=step)

    def _first_good(self, load, max_step: int | None = None):
        steps = [s for s in self.steps() if max_step is None or s <= max_step]
        if not steps:
            raise RuntimeFailure(f"no checkpoint in {self.directory}")
        problems = []
        versions = set()
        for step in reversed(steps):
            try:
                value = load(step)
            except FormatMismatch as e:  # not damage: a format this groove does not read
                versions.add(str(e))
                continue
            except Exception as e:  # orbax raises many kinds on damaged files
                reason = " ".join(str(e).split())[:200] or type(e).__name__
                problems.append(f"step {step}: {reason}")
                warnings.warn(
                    f"checkpoint {step} in {self.directory} is unusable ({reason}); trying an older one",
                    CheckpointWarning,
                    stacklevel=3,
                )
                continue
            return step, value
        if versions and not problems:
            raise RuntimeFailure(
                f"the checkpoints in {self.directory} were written by another version of groove "
                f"({'; '.join(sorted(versions))}); continue the run with that version, or start a new one"
            )
        raise RuntimeFailure(f"no usable checkpoint in {self.directory} ({'; '.join(problems)})")


def find_checkpoint_dir(ref: str, root: Path, flag: str = "--resume") -> Path:
    """``--resume`` (or ``flag``) accepts a checkpoint directory or a run id (looked up under ``root``)."""
    p = Path(ref).expanduser()
    if p.is_dir():
        return p.resolve()
    if "/" not in ref and (root / ref).is_dir():
        return (root / ref).resolve()
    raise RuntimeFailure(f"{flag} {ref}: no checkpoint directory {p} and no run {ref!r} under {root}")
