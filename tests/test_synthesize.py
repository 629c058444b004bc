"""Index synthesis: falsifier-guided search, the certificate as the judge."""

import casadi as ca
import numpy as np
import pytest

from safefilter import SSA, ControlAffineSystem, ObstacleModel, StateIndex
from verify import distance_family, synthesize
from verify.falsify import violation

SYSTEM = ControlAffineSystem.double_integrator(2, u_max=0.04, v_max=None)
OBSTACLE = ObstacleModel.constant_velocity(2)
REL = 0.01  # relative speed per axis (robot and obstacle up to 0.005 each)
X_BOX = ([0, 0, -REL, -REL], [0, 0, REL, REL])
O_BOX = ([-0.18, -0.18, 0, 0], [0.18, 0.18, 0, 0])


def where(index):
    x, o = index.system.state, index.obstacle.state
    d = ca.norm_2(x[:2] - o[:2])
    return [d - 0.03, 0.18 - d]


def test_synthesis_finds_a_gain_the_certificate_proves():
    """k = 0.02 and 0.1 are invalid here (refuted by sampling or the certificate); the
    search must come back with a proved k, never with an invalid one."""
    result = synthesize(
        distance_family(SYSTEM, OBSTACLE), {"k": [0.02, 0.1, 1.0]}, X_BOX, O_BOX, 0.5,
        where=where, max_boxes=1_000_000,
    )  # fmt: skip
    assert result.status == "proved" and result.certificate.status == "proved"
    assert result.params["k"] == 1.0
    verdicts = {c.params["k"]: c.verdict for c in result.candidates}
    assert verdicts[0.02] in ("falsified", "refuted") and verdicts[0.1] in ("falsified", "refuted")
    rng = np.random.default_rng(0)  # the proved index: no sampled state lacks a safe control
    filt = SSA(result.index, 0.5)
    for _ in range(300):
        x = rng.uniform(X_BOX[0], X_BOX[1])
        o = rng.uniform(O_BOX[0], O_BOX[1])
        d = np.linalg.norm(x[:2] - o[:2])
        if 0.03 <= d <= 0.18:
            assert violation(filt, x, o) <= 1e-9


def test_no_valid_member_is_reported_not_found():
    result = synthesize(
        distance_family(SYSTEM, OBSTACLE), {"k": [0.01, 0.02]}, X_BOX, O_BOX, 0.5,
        where=where, rounds=1, max_boxes=200_000,
    )  # fmt: skip
    assert result.status == "not found" and result.index is None
    assert all(c.verdict != "proved" for c in result.candidates) and len(result.candidates) >= 2


def test_everywhere_synthesizes_an_index_a_cbf_is_always_feasible_with():
    """x_dot = u + 3 exp(-(x + 1)^2), |u| <= 1, phi = x - c: a CBF (gamma 0.5) has no
    control at x = -1 unless c >= 3 (margin 2 - 0.5 (1 + c)), though SSA's claim holds
    for every c here (phi >= 0 only where the push is weak)."""
    x, u = ca.SX.sym("x", 1), ca.SX.sym("u", 1)
    push = 3.0 * ca.exp(-((x[0] + 1) ** 2))
    system = ControlAffineSystem.from_dynamics(x, u, x_dot=u + push, u_min=[-1], u_max=[1])
    family = lambda c: StateIndex(system, [x[0] - c])  # noqa: E731
    box, grid = ([-3.0], [2.0]), {"c": [1.0, 2.0, 4.0]}
    ssa = synthesize(family, grid, box, None, 0.5, rounds=0, max_boxes=50_000)
    assert ssa.status == "proved" and "falsified" not in [c.verdict for c in ssa.candidates]
    cbf = synthesize(family, grid, box, None, 0.5, everywhere=True, rounds=0, max_boxes=50_000)
    assert cbf.status == "proved" and cbf.params == {"c": 4.0}
    assert [c.verdict for c in cbf.candidates[:2]] == ["falsified", "falsified"]
    assert cbf.certificate.status == "proved"


@pytest.mark.parametrize("space", [{"k": []}, {"k": 1.0}, {"k": ["a"]}, {"k": [1.0, float("nan")]}])
def test_a_bad_grid_is_named(space):
    with pytest.raises(ValueError, match=r"space\['k'\] must be a non-empty list of finite"):
        synthesize(distance_family(SYSTEM, OBSTACLE), space, X_BOX, O_BOX, 0.5, where=where)


def test_a_bad_number_of_rounds_is_named():
    with pytest.raises(ValueError, match="rounds must be an integer >= 0; got 1.5"):
        synthesize(distance_family(SYSTEM, OBSTACLE), {"k": [1.0]}, X_BOX, O_BOX, 0.5, rounds=1.5)
