"""Joint limits of a 3-joint arm under velocity control: six rows, no obstacle.

The single integrator ``q_dot = u`` (|u_i| <= 2 rad/s), the limits ``|q_i| <= pi/2``
padded by 0.3, and a proportional controller tracking a sinusoid that leaves the limits.
A CBF with ``gamma = 1`` keeps every joint inside ``[-pi/2 + 0.3, pi/2 - 0.3]``.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from safefilter import CBF, ControlAffineSystem, StateIndex
from verify import Simulation, simulate

if not __package__:  # run as a script from any folder: python examples/joint_limits.py
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from examples._figure import finish, main  # noqa: E402

if TYPE_CHECKING:
    from matplotlib.figure import Figure

JOINTS = 3
Q_LIMIT = np.pi / 2
PADDING = 0.3
U_MAX = 2.0
GAMMA = 1.0
AMPLITUDE = np.array([2.0, 1.8, 2.2])
OMEGA = np.array([0.5, 0.7, 0.4])


def system() -> ControlAffineSystem:
    """q_dot = u for three joints, |u_i| <= U_MAX."""
    q, u = ca.SX.sym("q", JOINTS), ca.SX.sym("u", JOINTS)
    return ControlAffineSystem.from_dynamics(q, u, x_dot=u, u_min=-U_MAX, u_max=U_MAX)


def limits(arm: ControlAffineSystem) -> StateIndex:
    """Rows q_i - (pi/2 - pad) and (-pi/2 + pad) - q_i."""
    bound = Q_LIMIT - PADDING
    return StateIndex.box(arm, arm.state, -bound, bound, name="joint_limits")


def build() -> CBF:
    """The filter: a CBF on the six joint-limit rows."""
    arm = system()
    return CBF(limits(arm), gamma=GAMMA)


def q_des(t: float) -> NDArray[np.float64]:
    """The (unsafe) desired joint positions: sinusoids beyond the limits."""
    return AMPLITUDE * np.sin(OMEGA * t)


def nominal(q: NDArray[np.float64], t: float) -> NDArray[np.float64]:
    """Proportional control toward q_des (gain 1)."""
    return 1.0 * (q_des(t) - q)


def run(filt: object | None = None, duration: float = 20.0, dt: float = 0.01) -> Simulation:
    """The closed loop from q = 0 (``filt`` may be the compiled filter)."""
    return simulate(filt or build(), np.zeros(JOINTS), None, nominal, duration, dt, substeps=2)


def safety(sim: Simulation) -> NDArray[np.float64]:
    """(T, 6) margins to the padded limits; >= 0 where they hold."""
    bound = Q_LIMIT - PADDING
    return np.hstack([bound - sim.x, sim.x + bound])


def plot(sim: Simulation, path: str | Path | None = None) -> Figure:
    """Joint positions and velocities against the limits and the references."""
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(2, JOINTS, figsize=(11, 5), sharex=True)
    for i in range(JOINTS):
        ax = axs[0, i]
        ax.plot(sim.t, sim.x[:, i], label="q (filtered)")
        ax.plot(sim.t, [q_des(t)[i] for t in sim.t], ":", label="q_des")
        for s in (-1, 1):
            ax.axhline(s * Q_LIMIT, color="red", ls="--", lw=0.8)
            ax.axhline(s * (Q_LIMIT - PADDING), color="blue", ls="--", lw=0.8)
        ax.set_title(f"joint {i}")
        axs[1, i].plot(sim.t[:-1], sim.u_ref[:, i], ":", label="nominal")
        axs[1, i].plot(sim.t[:-1], sim.u[:, i], label="filtered")
        axs[1, i].set_xlabel("t [s]")
    axs[0, 0].set_ylabel("position [rad]")
    axs[1, 0].set_ylabel("velocity [rad/s]")
    axs[0, 0].legend(loc="lower left", fontsize=7)
    axs[1, 0].legend(loc="lower left", fontsize=7)
    return finish(fig, "joint limits (red) padded by 0.3 (blue): CBF, no obstacle", path)


def _draw(out: Path) -> str:
    sim = run(build().compile())
    plot(sim, out)
    return f"smallest margin {safety(sim).min():.4f} rad (>= 0: every constraint held)"


if __name__ == "__main__":
    main("joint_limits", __doc__, _draw)
