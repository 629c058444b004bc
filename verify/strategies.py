"""Hypothesis strategies for the filters' laws, and the test profiles.

Profiles: ``fast`` (the default, for every CI run: 25 examples, derandomised so that
each run checks the same ones) and ``ci`` (300 fresh examples per law, to search).
Both have no deadline. Choose one with ``HYPOTHESIS_PROFILE=ci``.
"""

from __future__ import annotations

import os

import numpy as np
from hypothesis import HealthCheck, assume, settings
from hypothesis import strategies as st

settings.register_profile(
    "fast",
    max_examples=25,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile(
    "ci", max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "fast"))

V_MAX = 0.02
"""Per-axis speed bound of the paper's robot and of the obstacles drawn here."""


def _floats(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False, width=64)


@st.composite
def robot_states(draw: st.DrawFn, speed: float = V_MAX) -> np.ndarray:
    """(px, py, vx, vy) with |v_i| <= speed."""
    return np.array(
        [
            draw(_floats(-0.5, 0.5)),
            draw(_floats(-0.5, 0.5)),
            draw(_floats(-speed, speed)),
            draw(_floats(-speed, speed)),
        ]
    )


@st.composite
def obstacles_near(
    draw: st.DrawFn,
    x: np.ndarray,
    max_obstacles: int = 5,
    spread: float = 0.15,
    speed: float = V_MAX,
) -> np.ndarray:
    """Up to ``max_obstacles`` obstacles (K, 4) within ``spread`` of the robot, not on it."""
    k = draw(st.integers(0, max_obstacles))
    rows = []
    for _ in range(k):
        off = np.array([draw(_floats(-spread, spread)), draw(_floats(-spread, spread))])
        if np.linalg.norm(off) < 1e-3:
            off = off + 1e-3
        rows.append(
            [
                x[0] + off[0],
                x[1] + off[1],
                draw(_floats(-speed, speed)),
                draw(_floats(-speed, speed)),
            ]
        )
    return np.array(rows, dtype=float).reshape(k, 4)


@st.composite
def scenes(
    draw: st.DrawFn, max_obstacles: int = 5, crowded: bool | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A robot state, nearby obstacles and a reference control in the policy's range.

    ``crowded`` scenes put the obstacles closer (and so often leave no safe control);
    by default hypothesis chooses.
    """
    x = draw(robot_states())
    tight = draw(st.booleans()) if crowded is None else crowded
    obs = draw(obstacles_near(x, max_obstacles, spread=0.07 if tight else 0.15))
    u_ref = np.array([draw(_floats(-0.005, 0.005)), draw(_floats(-0.005, 0.005))])
    return x, obs, u_ref


@st.composite
def safe_starts(
    draw: st.DrawFn,
    phi_fn,
    d_min: float,
    n_obstacles: int = 1,
    robot_speed: float = 0.01,
    obstacle_speed: float = 0.01,
) -> tuple[np.ndarray, np.ndarray]:
    """A robot at the origin and obstacles heading for it, each with phi <= 0, d >= d_min.

    Every obstacle moves towards the robot (up to 30 degrees off) at up to
    ``obstacle_speed``, so the filter has work to do.
    """
    x = np.array(
        [
            0.0,
            0.0,
            draw(_floats(-robot_speed, robot_speed)),
            draw(_floats(-robot_speed, robot_speed)),
        ]
    )
    rows = []
    for _ in range(n_obstacles):
        ang = draw(_floats(0.0, 2 * np.pi))
        dist = draw(_floats(d_min * 1.05, 0.4))
        heading = ang + np.pi + draw(_floats(-np.pi / 6, np.pi / 6))
        speed = draw(_floats(0.0, obstacle_speed))
        rows.append(
            [
                dist * np.cos(ang),
                dist * np.sin(ang),
                speed * np.cos(heading),
                speed * np.sin(heading),
            ]
        )
    obs = np.array(rows)
    phi = np.array([float(phi_fn(x, o)) for o in obs])
    assume(np.all(phi <= 0.0))
    return x, obs


@st.composite
def crowds(
    draw: st.DrawFn, dim: int, max_obstacles: int = 64, u_max: float = 0.04
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A ``dim``-dimensional double integrator among up to ``max_obstacles`` obstacles
    0.1 to 0.3 away, and a reference control in the box ``|u| <= u_max``.

    For the solvers' laws at sizes beyond the paper's. Shrinking moves every obstacle
    onto one ray at one distance, so the degenerate scenes (duplicated obstacles, and
    so duplicated or parallel rows) are among those drawn.
    """
    from hypothesis.extra.numpy import arrays

    k = draw(st.integers(1, max_obstacles))
    x = np.r_[
        draw(arrays(np.float64, dim, elements=_floats(-0.5, 0.5))),
        draw(arrays(np.float64, dim, elements=_floats(-V_MAX, V_MAX))),
    ]
    ray = draw(arrays(np.float64, (k, dim), elements=_floats(-1.0, 1.0)))
    norm = np.linalg.norm(ray, axis=1, keepdims=True)
    ray = np.where(norm > 1e-3, ray / np.maximum(norm, 1e-3), np.eye(dim)[0])
    dist = draw(arrays(np.float64, (k, 1), elements=_floats(0.1, 0.3)))
    vel = draw(arrays(np.float64, (k, dim), elements=_floats(-0.015, 0.015)))
    obs = np.c_[x[:dim] + ray * dist, vel]
    u_ref = draw(arrays(np.float64, dim, elements=_floats(-u_max, u_max)))
    return x, obs, u_ref
