"""`groove train`'s progress: running means over ended lifetimes, the ETA without the
first step, a bar on a terminal and plain lines elsewhere."""

from __future__ import annotations

import io
import types

import pytest

from services.cli.common import MetaTrainProgress, RunningMean


def report(**metrics):
    return types.SimpleNamespace(metrics=metrics)


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_running_mean_weights_by_count_and_forgets_past_its_window():
    r = RunningMean(window=4)
    assert r.value is None
    r.add(float("nan"), 3)  # a step where nothing was reported
    r.add(1.0, 0)
    assert r.value is None
    r.add(1.0, 1)
    r.add(0.0, 3)
    assert r.value == pytest.approx(0.25)
    r.add(2.0, 2)  # the first batch drops out: 3 + 2 lifetimes fill the window of 4
    assert r.value == pytest.approx((0.0 * 3 + 2.0 * 2) / 5)


def test_plain_lines_every_n_steps_off_a_terminal_with_an_eta_from_steps_after_the_first():
    out, clock = io.StringIO(), Clock()
    p = MetaTrainProgress(total=10, initial=0, stream=out, every=5, now=clock)
    clock.t = 75.0  # the first step: compilation and the step-0 validation
    p.update(report(**{"lifetime/reported": 0}))
    for i in range(2, 11):
        clock.t = 75.0 + 2.0 * (i - 1)  # then 2 s a step
        p.update(report(**{"lifetime/reported": 2, "lifetime/a2c_normalized_return": 0.5 + 0.1 * (i % 2),
                           "lifetime/regret": 0.2}))
        if i == 5:
            lines = out.getvalue().splitlines()
            assert lines == ["meta-step 5/10  2.00 s/step, ETA 0:10, A2C-normalised return 0.550, regret 0.200"]
    p.close()
    text = out.getvalue()
    assert "\r" not in text and "nan" not in text
    assert text.splitlines()[-1].startswith("meta-step 10/10  2.00 s/step, ETA 0:00")


def test_the_fields_are_blank_until_a_lifetime_ends():
    out = io.StringIO()
    p = MetaTrainProgress(total=2, initial=0, stream=out, every=1, now=Clock())
    p.update(report(**{"lifetime/reported": 0, "lifetime/regret": float("nan")}))
    assert out.getvalue().strip() == "meta-step 1/2  A2C-normalised return —, regret —"


def test_a_terminal_gets_a_bar():
    class Tty(io.StringIO):
        def isatty(self):
            return True

    out, clock = Tty(), Clock()
    p = MetaTrainProgress(total=3, initial=0, stream=out, now=clock)
    for i in range(3):
        clock.t = float(i)
        p.update(report(**{"lifetime/reported": 1, "lifetime/a2c_normalized_return": 0.9, "lifetime/regret": 0.1}))
    p.close()
    assert "meta-train" in out.getvalue() and "\r" in out.getvalue()
