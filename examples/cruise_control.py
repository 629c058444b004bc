"""Adaptive cruise control: a barrier in the robot's own state, no obstacle model.

State ``(v_f, v_l, D)``: the follower's and the leader's speed and the gap; control the
follower's wheel force ``F`` in ``[-c_d m g, c_a m g]``; quadratic drag
``F_r(v) = 0.1 + 5 v + 0.25 v^2``; the leader at constant speed::

    v_f_dot = (F - F_r(v_f)) / m,   v_l_dot = 0,   D_dot = v_l - v_f

The headway barrier ``h = D - T v_f - (v_l - v_f)^2 / (2 c_d g)`` (phi = -h) is a state
index; a proportional controller drives toward ``v_des = 24`` m/s, faster than the leader.
``--clf`` runs cbfpy's CLF-CBF instead (:func:`tracking`): the filter itself tracks
``v_des`` through the CLF ``V = (v_f - v_des)^2`` (rate 1, relaxation penalty 10), with
the cost ``1/2 u H u + F u``, ``H = 2 / m^2``, ``F = -2 F_r(v_f) / m^2``, and no nominal
controller.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from safefilter import CBF, CLF, ControlAffineSystem, QuadraticCost, StateIndex
from verify import Simulation, simulate

if not __package__:  # run as a script from any folder: python examples/cruise_control.py
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from examples._figure import finish, main  # noqa: E402

if TYPE_CHECKING:
    from matplotlib.figure import Figure

G = 9.81
MASS = 1650.0
DRAG = (0.1, 5.0, 0.25)
V_DES = 24.0
T_HEADWAY = 1.8
C_D = C_A = 0.3
GAMMA = 1.0
GAIN = 1000.0
X0 = np.array([20.0, 14.0, 100.0])


def drag(v: object) -> object:
    """F_r(v) = f0 + f1 v + f2 v^2, in newtons."""
    return DRAG[0] + DRAG[1] * v + DRAG[2] * v**2  # type: ignore[operator]


def system() -> ControlAffineSystem:
    """The follower and leader, force control within the braking and throttle limits."""
    z, u = ca.SX.sym("z", 3), ca.SX.sym("F", 1)
    v_f, v_l = z[0], z[1]
    z_dot = ca.vertcat((u[0] - drag(v_f)) / MASS, 0.0, v_l - v_f)
    return ControlAffineSystem.from_dynamics(
        z, u, x_dot=z_dot, u_min=[-C_D * MASS * G], u_max=[C_A * MASS * G], name="acc"
    )


def headway(car: ControlAffineSystem) -> StateIndex:
    """phi = -h of the headway barrier."""
    v_f, v_l, gap = car.state[0], car.state[1], car.state[2]
    h = gap - T_HEADWAY * v_f - 0.5 * (v_l - v_f) ** 2 / (C_D * G)
    return StateIndex(car, -h, name="headway")


def build() -> CBF:
    """The filter: a CBF (gain 1) on the headway row."""
    return CBF(headway(system()), gamma=GAMMA)


CLF_RATE, CLF_PENALTY = 1.0, 10.0


def tracking() -> CBF:
    """cbfpy's adaptive cruise control CLF-CBF: the headway barrier hard, the speed CLF
    relaxed, the cost ``1/2 u^T H u + F^T u`` (the call takes ``u_ref=None``)."""
    car = system()
    v_f = car.state[0]
    speed = CLF(car, (v_f - V_DES) ** 2, rate=CLF_RATE, penalty=CLF_PENALTY, name="speed")
    cost = QuadraticCost(car, 2.0 / MASS**2, -2.0 * drag(v_f) / MASS**2)
    return CBF(headway(car), gamma=GAMMA, clf=speed, cost=cost)


def nominal(z: NDArray[np.float64], t: float) -> NDArray[np.float64]:
    """Proportional control of the follower's speed toward V_DES."""
    del t
    return np.array([GAIN * (V_DES - z[0])])


def run(filt: object | None = None, duration: float = 60.0, dt: float = 0.05) -> Simulation:
    """The closed loop (``filt`` may be the compiled filter; one with a cost runs without
    the nominal controller)."""
    filt = filt or build()
    plain = getattr(filt, "filter", filt)
    policy = None if getattr(plain, "cost", None) is not None else nominal
    return simulate(filt, X0, None, policy, duration, dt, substeps=5)


def safety(sim: Simulation) -> NDArray[np.float64]:
    """(T, 1) the barrier h in metres; >= 0 where the headway holds."""
    v_f, v_l, gap = sim.x.T
    return (gap - T_HEADWAY * v_f - 0.5 * (v_l - v_f) ** 2 / (C_D * G))[:, None]


def plot(sim: Simulation, path: str | Path | None = None, clf: bool = False) -> Figure:
    """Speeds, the gap against the headway it needs, and the force (``clf``: the CLF-CBF
    run, whose reference is the cost's own minimiser)."""
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 3, figsize=(12, 3.4))
    axs[0].plot(sim.t, sim.x[:, 0], label="follower")
    axs[0].plot(sim.t, sim.x[:, 1], label="leader")
    axs[0].axhline(V_DES, color="k", ls=":", label="v_des")
    axs[0].set_ylabel("speed [m/s]")
    axs[0].legend(fontsize=7)
    axs[1].plot(sim.t, sim.x[:, 2], label="gap D")
    axs[1].plot(sim.t, sim.x[:, 2] - safety(sim)[:, 0], "--", label="needed")
    axs[1].set_ylabel("[m]")
    axs[1].legend(fontsize=7)
    axs[2].plot(sim.t[:-1], sim.u_ref[:, 0], ":", label="cost's minimiser" if clf else "nominal")
    axs[2].plot(sim.t[:-1], sim.u[:, 0], label="filtered")
    axs[2].set_ylabel("force [N]")
    axs[2].legend(fontsize=7)
    for ax in axs:
        ax.set_xlabel("t [s]")
    what = (
        "CLF-CBF: the speed CLF relaxed, the headway barrier hard"
        if clf
        else ("a CBF on the headway (state index, no obstacle)")
    )
    return finish(fig, f"adaptive cruise control: {what}", path)


def _draw(out: Path, clf: bool = False) -> str:
    sim = run((tracking() if clf else build()).compile())
    plot(sim, out, clf)
    speed = f"; final speed {sim.x[-1, 0]:.2f} m/s" if clf else ""
    return f"smallest margin {safety(sim).min():.4f} m (>= 0: every constraint held){speed}"


if __name__ == "__main__":
    main(
        "cruise_control", __doc__, _draw,
        {"clf": "cbfpy's CLF-CBF: the filter tracks v_des itself (no nominal controller)"},
    )  # fmt: skip
