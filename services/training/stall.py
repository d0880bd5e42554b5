"""A run that completes no meta-step says why, once a minute, instead of waiting in silence.

`StallWatch` is a daemon thread beside the coordinator's loop. The loop tells it when each
meta-step ends; when none has ended for several times the recent step time (and at least
``floor_s``), it prints one line each ``every_s`` saying how long it has been and what the
step waits for (``describe()``: the calls in flight, which learner, scorer or buffer call,
on which node, and for an actor Ray has not created yet what it asks for and what the live
nodes have free), and records ``fault/stalled_s``. The first step of a process (its
compile) is not a stall: the watch starts counting after it. A run's start (its actors
handed their rows and the buffer its state) has a watch of its own (``starting``).
"""

from __future__ import annotations

import statistics
import threading
import time
from collections import deque
from typing import Callable


class StallWatch:
    def __init__(self, describe: Callable[[], str], say: Callable[[str], None], record=None, factor: float = 5.0,
                 floor_s: float = 60.0, every_s: float = 60.0, poll_s: float = 5.0, clock=time.monotonic,
                 starting: bool = False):
        self.describe, self.say, self.record = describe, say, record
        # `starting`: the watch of a run's start (its actors handed their state), which has no
        # step time yet: it counts from its creation, against ``floor_s``
        self.starting = starting
        self.factor, self.floor_s, self.every_s, self.poll_s, self.clock = factor, floor_s, every_s, poll_s, clock
        self.recent: deque[float] = deque(maxlen=20)
        self.last_done: float | None = None  # None until the first step (its compile) is done
        self.last_said = float("-inf")
        self.step = 0
        self.stalled_s = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if starting:
            self.last_done = clock()

    def step_done(self, step: int, seconds: float, first: bool = False) -> None:
        if not first:
            self.recent.append(seconds)
        self.step, self.last_done = step, self.clock()

    def bound_s(self) -> float:
        recent = statistics.median(self.recent) if self.recent else 0.0
        return max(self.floor_s, self.factor * recent)

    def check(self) -> str | None:
        """The line to say now, if the run is stalled and a minute has passed since the last."""
        if self.last_done is None:
            return None
        now = self.clock()
        idle = now - self.last_done
        if idle <= self.bound_s() or now - self.last_said < self.every_s:
            return None
        self.last_said, self.stalled_s = now, idle
        recent = statistics.median(self.recent) if self.recent else float("nan")
        try:
            what = self.describe()
        except Exception as e:  # a look that fails must not end the run
            what = f"(could not tell: {' '.join(str(e).split())[:120]})"
        line = (f"groove train: still starting after {idle:.0f} s; waiting for {what}" if self.starting else
                f"groove train: no meta-step for {idle:.0f} s since step {self.step} (recent steps {recent:.1f} s); "
                f"waiting for {what}")
        if self.record is not None:
            try:
                self.record({"fault/stalled_s": idle}, self.step)
            except Exception:
                pass
        return line

    def _loop(self) -> None:
        while not self._stop.wait(self.poll_s):
            line = self.check()
            if line:
                self.say(line)

    def start(self) -> "StallWatch":
        self._thread = threading.Thread(target=self._loop, name="groove-stall-watch", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2 * self.poll_s)
