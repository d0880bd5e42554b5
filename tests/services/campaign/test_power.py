"""The power the campaign states is the exact permutation test's, simulated."""

from __future__ import annotations

import numpy as np
import pytest

from services.campaign import power


def test_the_confirmations_power_at_its_observed_spread():
    # 5 against 5 runs, SD 0.09 over seeds, one-sided at 0.05: about 0.09, 0.20 and 0.48 at
    # differences of 0.02, 0.05 and 0.10 (a noncentral t gives 0.09, 0.21, 0.49).
    got = [power.permutation_power(5, 5, d, 0.09) for d in (0.02, 0.05, 0.10)]
    assert got == pytest.approx([0.09, 0.20, 0.48], abs=0.03)


def test_six_seeds_per_arm_at_0_15():
    assert power.permutation_power(6, 6, 0.15, 0.09) == pytest.approx(0.85, abs=0.03)
    assert power.runs_for_power(0.15, 0.09) == 6


def test_a_design_that_cannot_reject_has_no_power():
    # 3 against 3, two-sided: the smallest p is 2/20 = 0.1 > 0.05, whatever the effect.
    assert power.permutation_power(3, 3, 10.0, 0.09, alternative="two-sided") == 0.0
    # and with no effect the rejection rate is at most alpha
    assert power.permutation_power(6, 6, 0.0, 0.09) <= 0.06


def test_pooled_sd_removes_each_arms_mean():
    a, b = [1.0, 2.0, 3.0], [11.0, 12.0, 13.0]
    assert power.pooled_sd([a, b]) == pytest.approx(1.0)
    assert power.pooled_sd([a, b]) == pytest.approx(np.std(a, ddof=1))
