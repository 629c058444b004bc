"""Unbounded controls (``u_min=-inf``, ``u_max=inf``, per control or one side only), as
cbfpy allows them: the projection is still a strictly convex QP, so every filter takes
them. Its answers, compiled and not, are those of qpOASES (the projection) and HiGHS (the
phase-one optimum, -inf where every row can be met with room), on random crowded scenes;
an infeasible result still names its conflict; verify refuses the claim with the fix."""

import shutil

import casadi as ca
import numpy as np
import pytest

from safefilter import CBF, SSA, ControlAffineSystem, ObstacleModel, SafetyIndex
from verify import certify
from verify.laws import independent_min_violation, independent_projection

BOXES = {
    "unbounded": ([-np.inf, -np.inf], [np.inf, np.inf]),
    "one side each": ([-0.04, -np.inf], [np.inf, 0.04]),
    "one control": ([-np.inf, -0.04], [np.inf, 0.04]),
}


def system(box):
    x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
    lo, hi = BOXES[box]
    speed = [] if box == "unbounded" else [(-0.02 - x[2:], ca.SX.eye(2), 0.02 - x[2:])]
    return ControlAffineSystem.from_dynamics(
        x, u, x_dot=ca.vertcat(x[2], x[3], u[0], u[1]), u_min=lo, u_max=hi,
        input_constraints=speed,
    )  # fmt: skip


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("box", sorted(BOXES))
def test_unbounded_controls_get_the_independent_solvers_answers(box, compiled):
    if compiled and shutil.which("cc") is None:
        pytest.skip("needs a C compiler")
    index = SafetyIndex.distance(system(box), ObstacleModel.constant_velocity(2), 0.12, 1.0)
    rng = np.random.default_rng(11)
    seen = {"projected": 0, "infeasible": 0}
    for kind in (SSA, CBF):
        filt = kind(index, 0.5)
        run = filt.compile(max_obstacles=6) if compiled else filt
        for _ in range(120):
            x = np.r_[0.0, 0.0, rng.uniform(-0.02, 0.02, 2)]
            k = int(rng.integers(1, 6))
            angle, r = rng.uniform(0, 2 * np.pi, k), rng.uniform(0.04, 0.15, k)
            obs = np.c_[r * np.cos(angle), r * np.sin(angle), rng.uniform(-0.015, 0.015, (k, 2))]
            u_ref = rng.uniform(-0.05, 0.05, 2)
            result = run(x, obs, u_ref)
            c, _, _ = filt.constraints(x, obs)
            assert np.all(np.isfinite(result.u))
            if c.safety_b.size == 0:
                continue
            t_star = independent_min_violation(c)
            if result.status == "infeasible":
                assert result.slack == pytest.approx(t_star, rel=1e-7, abs=1e-12)
                assert filt.conflict(x, obs) is not None
            else:
                assert t_star <= 1e-9
            if result.status == "projected":
                want = independent_projection(filt.metric(x, obs), u_ref, c)
                np.testing.assert_allclose(result.u, want, atol=1e-8)
            seen[result.status] = seen.get(result.status, 0) + 1
    assert seen["projected"] > 50 and (box == "unbounded" or seen["infeasible"] > 5)


def test_verify_refuses_an_unbounded_claim_with_the_fix():
    index = SafetyIndex.distance(
        system("one control"), ObstacleModel.constant_velocity(2), 0.12, 1.0
    )
    box = ([0, 0, -0.02, -0.02], [0, 0, 0.02, 0.02])
    with pytest.raises(ValueError, match="bounded control box.*finite bounds"):
        certify(index, box, ([-0.18, -0.18, 0, 0], [0.18, 0.18, 0, 0]), 0.5)
