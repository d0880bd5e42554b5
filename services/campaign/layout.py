"""Where a campaign keeps what it knows, and what each run has been through.

Two places, so that what is committed names nothing of one machine:

    DIR/                         the campaign's evidence (default <home>/campaigns/NAME; any
      campaign.json              folder, e.g. one under docs/, to commit it): the registration
      plan.yaml                  (name, plan sha256, commit, parent run id), the frozen plan,
      parent_runs.json           parent runs recreated where the registration's store was lost,
      runs/<arm>-<seed>/         per run: attempts.json (every job submitted for it and how it
        attempts.json            ended), trained.json (run id, commits, validation and logging
        trained.json             record), the η files, one <set>.<best|last>.json per scored set
        eta_best.groove ...
      external/<arm>-<i>/        η trained elsewhere, scored on the plan's sets
      report.json, report.md     `groove campaign report`
    <home>/campaigns/NAME.json   this machine's side: DIR, the tracking URI, the local head
    <home>/checkpoints/campaigns/NAME/<arm>-<seed>/   the runs' checkpoints
    <home>/campaigns/code/<commit>/                   the registered commit's tree, as jobs run it
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

from services.runtime import paths
from services.runtime.errors import UsageError

CHECKPOINTS = {"best": "best", "last": "latest"}  # the plan's word -> `groove export-eta --which`


def write_json(path: Path, data) -> None:
    """Atomically (a driver killed mid-write leaves the old file, never half a new one)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=False) + "\n")
    os.replace(tmp, path)


def read_json(path: Path, default=None):
    return json.loads(path.read_text()) if path.exists() else default


def run_name(arm: str, seed: int) -> str:
    return f"{arm}-{seed}"


@dataclasses.dataclass
class Campaign:
    """One registered campaign on this machine."""

    name: str
    dir: Path
    tracking_uri: str
    more_dirs: tuple[Path, ...] = ()  # read-only: runs of an unregistered study kept in other folders

    # -- files ------------------------------------------------------------------------------

    @property
    def record(self) -> dict:
        return read_json(self.dir / "campaign.json", {})

    @property
    def parent_run_id(self) -> str:
        """The MLflow run the campaign's runs hang under: the registration's, or the one that
        replaced it where its store was lost (`register.restore_parent`)."""
        history = read_json(self.dir / "parent_runs.json", [])
        return history[-1]["run_id"] if history else self.record["parent_run_id"]

    @property
    def plan_file(self) -> Path:
        return self.dir / "plan.yaml"

    def run_dir(self, arm: str, seed: int) -> Path:
        own = self.dir / "runs" / run_name(arm, seed)
        found = [d / "runs" / run_name(arm, seed) for d in self.more_dirs]
        return next((d for d in found if d.is_dir()), own) if not own.exists() else own

    def checkpoint_dir(self, arm: str, seed: int) -> Path:
        return paths.groove_home() / "checkpoints" / "campaigns" / self.name / run_name(arm, seed)

    def attempts(self, arm: str, seed: int) -> list[dict]:
        return read_json(self.run_dir(arm, seed) / "attempts.json", [])

    def add_attempt(self, arm: str, seed: int, attempt: dict) -> None:
        d = self.run_dir(arm, seed)
        d.mkdir(parents=True, exist_ok=True)
        write_json(d / "attempts.json", [*self.attempts(arm, seed), {**attempt, "submitted": _now()}])

    def end_attempt(self, arm: str, seed: int, job: str, status: str, message: str = "", node: str | None = None) -> None:
        attempts = self.attempts(arm, seed)
        for a in attempts:
            if a["job"] == job and "ended" not in a:
                a.update(ended=_now(), status=status, **({"message": message[:300]} if message else {}),
                         **({"driver_node": node} if node else {}))
        write_json(self.run_dir(arm, seed) / "attempts.json", attempts)

    def trained(self, arm: str, seed: int) -> dict | None:
        return read_json(self.run_dir(arm, seed) / "trained.json")

    def score_file(self, arm: str, seed: int, set_name: str, which: str) -> Path:
        return self.run_dir(arm, seed) / f"{set_name}.{CHECKPOINTS[which]}.json"

    # -- this machine's side ------------------------------------------------------------------

    @staticmethod
    def pointer(name: str) -> Path:
        return paths.groove_home() / "campaigns" / f"{name}.json"

    def save_pointer(self, **extra) -> None:
        p = self.pointer(self.name)
        p.parent.mkdir(parents=True, exist_ok=True)
        old = read_json(p, {})
        write_json(p, {**old, "dir": str(self.dir.resolve()), "tracking_uri": self.tracking_uri, **extra})

    def local(self) -> dict:
        return read_json(self.pointer(self.name), {})

    @classmethod
    def find(cls, name: str, directory: str | None = None) -> "Campaign":
        """The campaign NAME registered on this machine (or the one in ``directory``)."""
        pointer = read_json(cls.pointer(name), None)
        if directory is not None:
            d = Path(directory)
        elif pointer is not None:
            d = Path(pointer["dir"])
        else:
            d = paths.groove_home() / "campaigns" / name
        record = read_json(d / "campaign.json")
        if record is None:
            raise UsageError(f"no campaign {name!r} is registered here (groove campaign register PLAN)"
                             + (f"; {d} holds no campaign.json" if directory else ""))
        if record["name"] != name:
            raise UsageError(f"{d} holds campaign {record['name']!r}, not {name!r}")
        uri = (pointer or {}).get("tracking_uri") or paths.default_tracking_uri()
        return cls(name=name, dir=d, tracking_uri=uri)


def code_dir(commit: str) -> Path:
    return paths.groove_home() / "campaigns" / "code" / commit


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
