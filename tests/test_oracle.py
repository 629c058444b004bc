"""The oracle (rl/oracle.py): a search over robot controls from copies of the real
environment finds an escape where there is an obvious one, none where every control
collides, honours the strips rule, and its episode report adds up."""

import gymnasium as gym
import numpy as np
import pytest

import envs  # noqa: F401
from envs.wrappers import SafetyFilterWrapper
from rl.oracle import HORIZONS, Snapshot, format_report, in_strips, run_episodes, search
from rl.variants import make_filter


@pytest.fixture(scope="module")
def ssa():
    return make_filter("ssa")


def staged(ssa, robot, positions, velocities):
    """The environment at a scene of our choosing (stepped once, so that its info says it)."""
    env = SafetyFilterWrapper(gym.make("ClusteredDynamic-v0"), ssa)
    env.reset(seed=0)
    w = env.unwrapped.world
    w.robot[0] = robot
    w.set_obstacles(0, positions, velocities)
    with env.unwrapped.filter_authority():
        _, _, _, _, info = env.unwrapped.step(np.zeros(2))
    return Snapshot(env.unwrapped, dict(info))


def test_an_obstacle_closing_in_from_one_side_is_escaped(ssa):
    start = staged(ssa, [0.0, 0.0, 0.0, 0.0], [[0.08, 0.0]], [[-0.02, 0.0]])
    verdict = search(start, ssa, "collision", lookahead=60, samples=0)
    assert verdict.found is not None


def test_a_closed_ring_is_not_escaped(ssa):
    """Eight obstacles at 0.035 all around, each moving in at the speed limit: whatever
    the robot does, one of them is within the collision distance at the next step."""
    angles = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    ring = 0.035 * np.c_[np.cos(angles), np.sin(angles)]
    start = staged(ssa, [0.0, 0.0, 0.0, 0.0], ring, -0.02 * ring / 0.035)
    verdict = search(start, ssa, "collision", lookahead=20, samples=5)
    assert verdict.found is None and verdict.tried == 2 + 8 + 5


def test_the_strips_rule(ssa):
    cfg = gym.make("ClusteredDynamic-v0").unwrapped.cfg
    assert in_strips(np.array([0.97, 0.0]), cfg) and in_strips(np.array([0.0, -0.97]), cfg)
    assert not in_strips(np.array([0.5, 0.5]), cfg)
    start = staged(ssa, [0.0, -0.99, 0.0, 0.0], [[0.5, 0.5]], [[0.0, 0.0]])  # at the start
    assert search(start, ssa, "collision", lookahead=10, samples=0).found == "brake"
    barred = search(start, ssa, "collision", lookahead=10, samples=0, forbid_strips=True)
    assert barred.found not in (None, "brake")  # staying at the wall is barred, leaving is not
    seam = staged(ssa, [0.9, 0.0, 0.02, 0.0], [[0.5, 0.5]], [[0.0, 0.0]])  # heading for the seam
    assert (
        search(seam, ssa, "collision", lookahead=10, samples=0, forbid_strips=True).found == "brake"
    )


def test_the_episode_report_adds_up(ssa):
    r = run_episodes(ssa, lambda obs: np.array([0.0, 0.005]), seeds=[0, 1], lookahead=20, samples=2)
    assert r.episodes == 2 and 0 <= r.strips_share <= 1
    for h in HORIZONS:
        assert r.avoidable[h] <= r.queried[h] <= r.collisions
        assert r.escapable[h] <= r.infeasible_queried[h] <= r.infeasible_episodes
    text = format_report("ssa", r, False)
    assert "| from H steps before a collision |" in text and "2 episodes" in text
