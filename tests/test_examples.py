"""The three examples beyond the paper's case: each closed loop keeps its constraints."""

import shutil

import numpy as np
import pytest

from examples import cruise_control, joint_limits, point_robot

pytestmark = pytest.mark.skipif(shutil.which("cc") is None, reason="the examples compile")


def test_joint_limits_hold_while_the_reference_leaves_them():
    filt = joint_limits.build()
    sim = joint_limits.run(filt.compile())
    margins = joint_limits.safety(sim)
    assert margins.min() >= -1e-9, f"a joint left its padded limit by {-margins.min():.3g}"
    bound = joint_limits.Q_LIMIT - joint_limits.PADDING
    desired = np.array([joint_limits.q_des(t) for t in sim.t])
    assert np.abs(desired).max() > bound + 0.3  # the reference does leave the limits
    assert np.abs(sim.x).max() > bound - 0.01  # and the arm goes to them
    assert {"passthrough", "projected"} <= set(sim.status)
    assert "infeasible" not in sim.status


def test_point_robot_avoids_the_obstacle_inside_the_box():
    sim = point_robot.run(point_robot.build().compile(max_obstacles=1))
    margins = point_robot.safety(sim)
    assert margins[:, 0].min() >= -1e-3, f"obstacle barrier {margins[:, 0].min():.3g}"
    assert margins[:, 1:].min() >= -1e-3, f"box left by {-margins[:, 1:].min():.3g}"
    gaps = np.linalg.norm(sim.x[:, :3] - sim.obstacles[:, 0, :3], axis=1)
    assert gaps.min() > point_robot.RADII  # no collision
    assert margins[:, 0].min() < 0.1 and margins[:, 1:].min() < 0.01  # both constraints bit
    assert np.linalg.norm(sim.x[-1, :3] - np.clip(point_robot.GOAL, -1, 1)) < 0.1


def test_cruise_control_keeps_the_headway_behind_a_slower_leader():
    sim = cruise_control.run(cruise_control.build().compile())
    h = cruise_control.safety(sim)[:, 0]
    assert h.min() >= -1e-6, f"headway barrier {h.min():.3g} m"
    assert sim.x[:, 0].max() > cruise_control.X0[0]  # speeds up first, toward v_des
    assert abs(sim.x[-1, 0] - sim.x[-1, 1]) < 0.5  # then follows the leader's speed
    assert "projected" in sim.status and "infeasible" not in sim.status


@pytest.mark.parametrize("module", [joint_limits, point_robot, cruise_control])
def test_examples_draw(module, tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sim = module.run(duration=1.0)
    fig = module.plot(sim, tmp_path / "example.png")
    plt.close(fig)
    assert (tmp_path / "example.png").stat().st_size > 10_000


def test_an_example_runs_as_a_script_from_any_folder(tmp_path):
    """``python examples/joint_limits.py`` from another folder: it runs, says where it
    wrote, and writes there (never over the figures in docs/)."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    docs = (root / "docs" / "joint_limits.png").stat().st_mtime_ns
    out = tmp_path / "figs" / "arm.png"
    proc = subprocess.run(
        [sys.executable, str(root / "examples" / "joint_limits.py"), "--out", str(out)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert f"figure saved to {out}" in proc.stdout and out.stat().st_size > 10_000
    assert (root / "docs" / "joint_limits.png").stat().st_mtime_ns == docs
