"""A stalled run says what it waits for, once a minute, and records how long."""

from __future__ import annotations

from services.training.stall import StallWatch


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_a_stalled_step_produces_one_line_a_minute_naming_the_wait():
    clock, recorded = Clock(), []
    watch = StallWatch(lambda: "learner 1, not created yet: it asks {CPU 0.5, GPU 1}", say=None,
                       record=lambda m, step: recorded.append((step, m)), clock=clock)
    assert watch.check() is None  # the first step (its compile) is not a stall
    watch.step_done(1, 30.0, first=True)
    for step in range(2, 12):
        clock.t += 2.0
        watch.step_done(step, 2.0)
    assert watch.bound_s() == 60.0  # five recent steps would be 10 s: at least a minute
    clock.t += 59.0
    assert watch.check() is None
    clock.t += 2.0
    line = watch.check()
    assert line.startswith("groove train: no meta-step for 61 s since step 11 (recent steps 2.0 s)")
    assert "learner 1, not created yet" in line and "\n" not in line
    assert recorded == [(11, {"fault/stalled_s": 61.0})]
    clock.t += 30.0
    assert watch.check() is None  # once a minute
    clock.t += 31.0
    assert "122 s" in watch.check()
    watch.step_done(12, 2.0)
    assert watch.check() is None


def test_slow_steps_raise_the_bound():
    clock = Clock()
    watch = StallWatch(lambda: "x", say=None, clock=clock)
    watch.step_done(1, 1.0, first=True)
    for s in range(2, 6):
        watch.step_done(s, 40.0)
    assert watch.bound_s() == 200.0
    clock.t += 150.0
    assert watch.check() is None


def test_a_describe_that_fails_does_not_end_the_run():
    clock = Clock()

    def broken():
        raise RuntimeError("state API down")

    watch = StallWatch(broken, say=None, clock=clock)
    watch.step_done(1, 1.0, first=True)
    clock.t += 100.0
    assert "could not tell: state API down" in watch.check()


def test_a_start_that_hangs_says_so_a_minute_in():
    """Seen on the network-namespace cluster: a run stuck handing a learner its rows after a
    node came back said nothing for fourteen minutes; a start has a watch of its own."""
    clock = Clock()
    watch = StallWatch(lambda: "learner 0 on node 3f9a0c1d (alive)", say=None, clock=clock, starting=True)
    clock.t += 59.0
    assert watch.check() is None
    clock.t += 2.0
    assert watch.check() == "groove train: still starting after 61 s; waiting for learner 0 on node 3f9a0c1d (alive)"
