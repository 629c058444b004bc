"""Three robots beyond the paper's case, each a closed loop behind a safety filter.

- :mod:`examples.joint_limits`: a 3-joint arm under velocity control, six joint-limit
  rows and no obstacle at all;
- :mod:`examples.point_robot`: a 3-D double integrator avoiding a moving obstacle while
  staying inside a box (relative degree two, lifted);
- :mod:`examples.cruise_control`: adaptive cruise control, a barrier in the robot's own
  state (follower speed, leader speed, gap) under quadratic drag.

Each module has ``build()`` (the filter), ``nominal`` (the unsafe reference controller),
``run()`` (the closed loop, a :class:`verify.Simulation`), ``safety(sim)`` (the
constraints as written, per step, >= 0 where they hold) and ``plot(sim, path)``. Run one
from any folder as a script, ``python examples/joint_limits.py [--out FILE]`` (or ``python
-m examples.joint_limits`` from the repository's root): it prints the smallest margin and
saves the figure to ``--out``, by default in the system's temporary folder.
"""
