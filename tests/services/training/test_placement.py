"""The CPU share of a run's actors: fits node by node, in Ray's 1/10000 units."""

from __future__ import annotations

from hypothesis import given, strategies as st

from services.training import placement
from services.training.placement import UNITS, fit_share, run_share


def slots(capacities, share) -> int:
    s = round(share * UNITS)
    return sum(int(c * UNITS + 1e-6) // s for c in capacities)


def test_amounts_in_rays_units_are_floored_past_float_error():
    assert placement.units(0.3) == 3000  # 0.3 * 10000 is 2999.9999999999995 in floats
    assert placement.units(0.66669) == 6666
    assert placement.units(8.0) == 80_000


def test_share_fits_node_by_node():
    assert fit_share([2.0], 5) == 0.4
    assert fit_share([2.0], 3) == 0.6666  # floored: three of 0.6667 would not fit in 2 CPUs
    assert fit_share([2.0], 1) == 1.0  # at most the cap
    assert fit_share([2.0], 1, cap=0.25) == 0.25
    assert fit_share([2.0], 1, cap=1 - 2**-53) == 1.0  # a cap within float error of 1 is 1
    # Three 1-CPU nodes hold five actors at 0.5, not at 3/5: 0.6 fits once per node.
    assert fit_share([1.0, 1.0, 1.0], 5) == 0.5
    assert fit_share([0.0002], 5) == 0.0  # nothing fits: the actors reserve no CPU
    assert fit_share([], 2) == 0.0


@given(st.lists(st.floats(0.0, 16.0), max_size=6), st.integers(1, 40), st.floats(0.01, 1.0))
def test_share_is_the_largest_that_fits(capacities, count, cap):
    share = fit_share(capacities, count, cap)
    # At most the cap as Ray's units hold it: floored, with the float error of a cap such
    # as 0.3 (2999.9999… units) or 1 − 2⁻⁵³ (9999.9999… units: the cap is 1) taken as whole.
    assert 0.0 <= share and round(share * UNITS) <= int(cap * UNITS + 1e-6)
    assert share == round(share * UNITS) / UNITS
    if share > 0:
        assert slots(capacities, share) >= count
    bigger = round(share * UNITS) + 1
    if bigger <= int(cap * UNITS + 1e-6):  # the cap, floored to Ray's units
        assert slots(capacities, bigger / UNITS) < count


def test_run_share_leaves_room_for_a_lost_node():
    # Two 2-CPU nodes, five actors: 0.4 each, so all five fit on whichever node is left.
    assert run_share(5, [2.0, 2.0]) == 0.4
    assert run_share(5, [0.0, 2.0, 2.0]) == 0.4  # a head with no CPUs is no node to lose
    assert run_share(5, [2.0]) == 0.4  # one node: all of it
    assert run_share(2, [4.0]) == 1.0
    assert run_share(4, [2.0, 0.0002]) == 0.5  # without the largest nothing fits: all nodes


def test_the_session_cluster_is_one_node_of_two_cpus(ray_cluster):
    assert placement.node_cpus() == [2.0]
    assert run_share(5) == 0.4
    free = placement.node_cpus(free=True)
    assert len(free) == 1 and 0.0 <= free[0] <= 2.0
    assert 0.0 <= placement.replacement_share(1, 0.4) <= 0.4
