"""Progress bars on stderr that stay out of the way of stdout's JSON.

`progress_bar` appears only once work has run for a couple of seconds, so quick commands
(and most tests) print nothing extra.
"""

from __future__ import annotations

import sys

from tqdm import tqdm


def progress_bar(total: int, desc: str, unit: str = "update", delay: float = 2.0) -> tqdm:
    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, delay=delay, dynamic_ncols=True, leave=False)


class TrainProgress:
    """`groove train`'s bar: meta-step, the rate and ETA (tqdm's own), mean lifetime
    return and mean regret."""

    def __init__(self, total: int, initial: int):
        self.bar = tqdm(
            total=total, initial=initial, desc="meta-train", unit="step", file=sys.stderr,
            dynamic_ncols=True, mininterval=1.0, smoothing=0.1,
        )
        self.ret = self.regret = float("nan")

    def update(self, report) -> None:
        m = report.metrics
        self.ret = m.get("lifetime/return", self.ret)
        self.regret = m.get("lifetime/regret", self.regret)
        # One rate: tqdm's own (smoothed steps/s or s/step); the postfix holds the science.
        self.bar.set_postfix({"return": f"{self.ret:.3f}", "regret": f"{self.regret:.3f}"}, refresh=False)
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()
