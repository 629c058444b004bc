"""certify_filter: each index of a filter judged by the claim the filter's rows make."""

import casadi as ca
import pytest

from safefilter import (
    CBF,
    SSA,
    ControlAffineSystem,
    ObstacleModel,
    ProbabilisticShield,
    SafetyIndex,
    StateIndex,
)
from verify import FilterCertificate, certify, certify_filter
from verify.falsify import violation


def pushed():
    """x_dot = u + 3 exp(-(x + 1)^2), |u| <= 1, phi = x - 1: the push is strong at x = -1,
    inside the safe set, where SSA constrains nothing and a CBF constrains the row."""
    x, u = ca.SX.sym("x", 1), ca.SX.sym("u", 1)
    drift = 3.0 * ca.exp(-((x[0] + 1) ** 2))
    system = ControlAffineSystem.from_dynamics(x, u, x_dot=u + drift, u_min=[-1], u_max=[1])
    return StateIndex(system, [x[0] - 1], name="limit")


def test_a_cbf_is_judged_by_its_own_claim_and_ssa_by_its():
    index, box = pushed(), ([-3.0], [2.0])
    cbf = certify_filter(CBF(index, gamma=0.5), box, max_boxes=20_000)
    assert isinstance(cbf, FilterCertificate) and cbf.everywhere
    assert cbf.status == "refuted" and cbf.refuted_index == "limit"
    x, o = cbf.counterexample
    assert violation(CBF(index, gamma=0.5), x, o) > 0 and x[0] < 1  # inside the safe set
    ssa = certify_filter(SSA(index, eta=0.5), box, max_boxes=20_000)
    assert ssa.status == "proved" and not ssa.everywhere and ssa.counterexample is None
    assert list(ssa.certificates) == ["limit"]


def test_every_index_of_a_mixed_filter_with_its_own_decay():
    """A distance index per obstacle (relative velocities, obstacle at rest, as the command
    line has them) and a velocity box, each with its own eta; the first index refuted
    stops the rest."""
    system = ControlAffineSystem.double_integrator(2, u_max=0.04, v_max=None)
    obstacle = ObstacleModel.constant_velocity(2)
    avoid = SafetyIndex.distance(system, obstacle, d_min=0.12, k=1.0, n=2.0)
    speed = StateIndex.box(system, system.state[2:], -0.01, 0.01, name="speed")
    x_box = ([0, 0, -0.01, -0.01], [0, 0, 0.01, 0.01])
    o_box = ([-0.18, -0.18, 0, 0], [0.18, 0.18, 0, 0])

    def where(index):
        if not index.per_obstacle:
            return []
        d = ca.norm_2(index.system.state[:2] - index.obstacle.state[:2])
        return [d - 0.03, 0.18 - d]

    both = certify_filter(SSA([avoid, speed], eta=[0.5, 1.0]), x_box, o_box, where=where)
    assert both.status == "proved" and list(both.certificates) == [avoid.name, "speed"]
    too_fast = certify_filter(SSA([avoid, speed], eta=[50.0, 1.0]), x_box, o_box, where=where)
    assert too_fast.status == "refuted" and list(too_fast.certificates) == [avoid.name]
    x, o = too_fast.counterexample
    assert violation(SSA(avoid, 50.0), x, o) > 0


def test_what_the_filter_decides_is_not_an_option():
    index, box = pushed(), ([-3.0], [2.0])
    with pytest.raises(ValueError, match="eta comes from the filter"):
        certify_filter(CBF(index, gamma=0.5), box, eta=0.1)
    with pytest.raises(ValueError, match="everywhere comes from the filter"):
        certify_filter(SSA(index, eta=0.5), box, everywhere=True)
    system = ControlAffineSystem.double_integrator(2, u_max=0.04, v_max=None)
    avoid = SafetyIndex.distance(system, ObstacleModel.constant_velocity(2), d_min=0.12, k=1.0)
    with pytest.raises(ValueError, match="pass o_box"):
        certify_filter(SSA(avoid), ([0] * 4, [0] * 4))
    with pytest.raises(ValueError, match="no Lie-derivative rows"):
        certify_filter(ProbabilisticShield(avoid), ([0] * 4, [0] * 4), ([0] * 4, [0] * 4))
    with pytest.raises(TypeError, match="needs a safety filter"):
        certify_filter(index, box)


def test_side_conditions_in_symbols_an_index_lacks_are_named():
    """A distance range in the obstacle's symbols, given to every index of a filter with a
    state index: refused before anything is certified, with the symbols and the fix."""
    system = ControlAffineSystem.double_integrator(2, u_max=0.04, v_max=None)
    obstacle = ObstacleModel.constant_velocity(2)
    avoid = SafetyIndex.distance(system, obstacle, d_min=0.12, k=1.0)
    speed = StateIndex.box(system, system.state[2:], -0.01, 0.01, name="speed")
    d = ca.norm_2(system.state[:2] - obstacle.state[:2])
    boxes = ([0, 0, -0.01, -0.01], [0, 0, 0.01, 0.01]), ([-0.18, -0.18, 0, 0], [0.18] * 2 + [0, 0])
    with pytest.raises(ValueError, match=r"uses symbols \['o_0', 'o_1'\].*function of each index"):
        certify_filter(SSA([avoid, speed]), *boxes, where=[d - 0.03])
    with pytest.raises(ValueError, match="not the robot state of index 'speed"):
        certify(speed, boxes[0], None, 0.5, where=[d - 0.03])
