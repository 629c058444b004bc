"""The paper's clustered dynamic environment as a gymnasium environment."""

from __future__ import annotations

import numbers
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from .config import ClusteredConfig
from .core import World


def check_seed(seed: Any) -> int | None:
    """``seed`` as a Python int (NumPy integers accepted) or None; anything else is refused."""
    if seed is None:
        return None
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, numbers.Integral):
        raise TypeError(f"seed must be an integer or None; got {seed!r}.")
    if seed < 0:
        raise ValueError(f"seed must be nonnegative; got {seed}.")
    return int(seed)


def check_action(action: Any, shape: tuple[int, ...], what: str = "action") -> NDArray[np.float64]:
    """``action`` as a finite float array of exactly ``shape``; a clear error otherwise."""
    if isinstance(action, np.ma.MaskedArray):
        raise ValueError(
            f"{what} is a masked array, whose mask a step cannot honour; pass "
            f"{what}.filled(value) (or a plain array)."
        )
    a = np.asarray(action)
    if a.dtype.kind == "b":
        raise ValueError(
            f"{what} must hold numbers, not booleans (True would be an acceleration of 1); "
            f"got {action!r:.80}."
        )
    if a.dtype.kind not in "iuf":
        raise ValueError(f"{what} must hold real numbers; got dtype {a.dtype}: {action!r:.80}.")
    if a.shape != shape:
        raise ValueError(f"{what} must have shape {shape}; got shape {a.shape}: {action!r:.80}.")
    a = a.astype(np.float64, copy=False)
    finite = np.isfinite(a)
    if not finite.all():
        bad = tuple(int(i) for i in np.argwhere(~finite)[0])
        raise ValueError(
            f"{what} must be finite; entry {bad if len(bad) > 1 else bad[0]} is {a[bad]} "
            "(check the policy's output)."
        )
    return a


def check_options(options: Any) -> None:
    """The clustered environments take no reset options: None or an empty dict."""
    if options is None or (isinstance(options, dict) and not options):
        return
    raise ValueError(
        f"reset takes no options (the environment has none); got options={options!r:.80}. "
        "Configure the environment with keywords at construction instead."
    )


def observation_space(cfg: ClusteredConfig) -> spaces.Box:
    """Box of the 6 observed numbers (x, y, vx, vy, x - x_o, y - y_o), in
    ``cfg.observation_dtype``."""
    width = cfg.arena_x[1] - cfg.arena_x[0]
    span_y = max(cfg.goal_y[1], cfg.field_y[1]) - min(cfg.robot_y_min, cfg.field_y[0]) + 1.0
    low = np.array([cfg.arena_x[0], cfg.robot_y_min, -cfg.v_max, -cfg.v_max, -width / 2, -span_y])
    high = np.array([cfg.arena_x[1], cfg.goal_y[1] + 1.0, cfg.v_max, cfg.v_max, width / 2, span_y])
    dtype = np.dtype(cfg.observation_dtype)
    return spaces.Box(low.astype(dtype), high.astype(dtype), dtype=dtype)


class ControlAuthority:
    """The two control ranges of the clustered environments and the switch between them.

    ``action_space`` is the learner's range (``policy_u_max``, the paper's +-0.005): what
    ``step`` accepts, clipping anything outside it to +-``policy_u_max`` (so a generic
    library's policy, scaled to ``action_space``, has the paper's authority and no more).
    ``filter_action_space`` is what a safety filter may apply (``filter_u_max``, +-0.04);
    ``step`` accepts it only inside ``with env.filter_authority():``, the path
    :class:`envs.SafetyFilterWrapper` takes, clipping to +-``filter_u_max`` there. The
    spaces are float32, as learners use; the clip is to the exact (float64) bounds, so an
    action of exactly +-0.005 passes unchanged.
    """

    cfg: ClusteredConfig
    _filtering = False

    def filter_authority(self) -> _Authority:
        """Within this block ``step`` takes controls in ``filter_action_space``."""
        return _Authority(self)

    def _clip(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        bound = self.cfg.filter_u_max if self._filtering else self.cfg.policy_u_max
        return np.clip(u, -bound, bound)

    def learner_action(self, action: Any, shape: tuple[int, ...], what: str = "action") -> NDArray:
        """``action`` as ``step`` takes it outside the filter's block: checked (numbers,
        not booleans; finite; this shape) and clipped to the learner's range. The wrappers
        give a policy's action this authority before the filter adds what safety needs."""
        bound = self.cfg.policy_u_max
        return np.clip(check_action(action, shape, what), -bound, bound)


class _Authority:
    """The ``with`` block of :meth:`ControlAuthority.filter_authority` (a plain object, not
    a generator: the wrappers enter one every step)."""

    __slots__ = ("before", "env")

    def __init__(self, env: ControlAuthority) -> None:
        self.env, self.before = env, False

    def __enter__(self) -> None:
        self.before, self.env._filtering = self.env._filtering, True

    def __exit__(self, *exc: object) -> None:
        self.env._filtering = self.before


def control_spaces(cfg: ClusteredConfig) -> tuple[spaces.Box, spaces.Box]:
    """(the learner's action space, the filter's), one robot each, float32."""
    p, u = cfg.policy_u_max, cfg.filter_u_max
    return spaces.Box(-p, p, (2,), dtype=np.float32), spaces.Box(-u, u, (2,), dtype=np.float32)


class ClusteredDynamicEnv(ControlAuthority, gym.Env[np.ndarray, np.ndarray]):
    """A robot crosses a field of 50 moving obstacles to reach a goal band.

    ## Description
    The paper's clustered dynamic environment (Chen, Liu et al. 2021). A double-integrator
    robot starts at the bottom of a 2 x 2 arena whose sides wrap around and must reach
    the band y in [1.0, 1.2]. Fifty obstacles move on quadratic paths through the
    obstacle field; one that leaves the field is replaced by a new one.

    ## Action Space
    ``Box(-0.005, 0.005, (2,))``: the acceleration a learning policy may ask for
    (``policy_u_max``); ``step`` clips an action outside it to it. A safety filter may
    apply more, ``filter_action_space`` (+-0.04, ``filter_u_max``), and only through
    ``with env.unwrapped.filter_authority(): env.step(u)``, which is what
    ``SafetyFilterWrapper`` does (see :class:`ControlAuthority`). Libraries that want
    [-1, 1] wrap the env in ``gymnasium.wrappers.RescaleAction(env, -1.0, 1.0)``.

    ## Observation Space
    6 numbers: (x, y, vx, vy, x - x_o, y - y_o) for the nearest obstacle (wrap-aware),
    float32 by default (``observation_dtype="float64"`` for doubles; the world and
    ``info`` are float64 either way).

    ## Rewards
    +2000 on reaching the goal, -500 on a collision, 0 otherwise.

    ## Episode End
    ``terminated`` on a collision (distance < 0.03) or on reaching the goal; the time
    limit (1000 steps, set at registration) truncates.

    ## Info
    ``robot_state`` (4,), ``obstacles`` (K, 4): the sensed obstacles (distance < 0.18),
    nearest first, positions as seen from the robot across the wrap boundary,
    ``collision``, ``success``, ``cost`` (1.0 on a collision step), ``min_distance``.

    ## Arguments
    ``render_mode`` ("rgb_array" or "human"), ``backend`` ("auto": C when a compiler is
    found, else NumPy; "c"; "numpy") and every field of
    :class:`envs.config.ClusteredConfig` as a keyword, with the paper's value as default.

    ## Threads and copies
    Separate environments are independent and may be stepped from separate threads; one
    environment stepped from two threads at once raises ``RuntimeError``. Environments
    pickle and deep-copy (the compiled step re-attaches on the other side).
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 30}

    def __init__(
        self, render_mode: str | None = None, backend: str = "auto", **config: Any
    ) -> None:
        self.cfg = ClusteredConfig.from_kwargs(**config)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']} or None; "
                f"got {render_mode!r}."
            )
        self.render_mode = render_mode
        self.action_space, self.filter_action_space = control_spaces(self.cfg)
        self.observation_space = observation_space(self.cfg)
        self._obs_dtype = np.dtype(self.cfg.observation_dtype)
        self.world = World(self.cfg, 1, cap=self.cfg.num_obstacles, backend=backend)
        self._renderer: Any = None
        self._started = False

    @property
    def policy_action_space(self) -> spaces.Box:
        """The learner's range: ``action_space`` (kept for code written before it was)."""
        return self.action_space  # type: ignore[return-value]

    @property
    def obstacle_states(self) -> NDArray[np.float64]:
        """All obstacles' (x, y, vx, vy) at the current step, shape (num_obstacles, 4)."""
        return np.concatenate([self.world.obstacle_pos[0], self.world.obstacle_vel[0]], axis=1)

    def _info(self) -> dict[str, Any]:
        out = self.world.out
        k = min(int(out["num_sensed"][0]), self.world.cap)
        collision = bool(out["collision"][0])
        return {
            "robot_state": self.world.robot[0].copy(),
            "obstacles": out["sensed"][0, :k].copy(),
            "collision": collision,
            "success": bool(out["success"][0]),
            "cost": 1.0 if collision else 0.0,
            "min_distance": float(out["min_distance"][0]),
        }

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float64], dict[str, Any]]:
        check_options(options)
        super().reset(seed=check_seed(seed))
        key = self.np_random.integers(0, 2**63, dtype=np.uint64)
        with self.world.guard:
            self.world.reset(np.array([0]), np.array([key], dtype=np.uint64))
        self._started = True
        if self.render_mode == "human":
            self.render()
        return self.world.out["obs"][0].astype(self._obs_dtype), self._info()

    def step(
        self, action: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], float, bool, bool, dict[str, Any]]:
        if not self._started:
            raise RuntimeError("call reset() before step().")
        u = self._clip(check_action(action, (2,))).reshape(1, 2)
        with self.world.guard:
            self.world.step(u)
            out = self.world.out
            info = self._info()
            obs, reward = out["obs"][0].astype(self._obs_dtype), float(out["reward"][0])
        terminated = info["collision"] or info["success"]
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, False, info

    def render(self) -> NDArray[np.uint8] | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode=...")
            return None
        from .render import Renderer

        if self._renderer is None:
            self._renderer = Renderer(self.cfg, human=self.render_mode == "human")
        return self._renderer.draw(self.world.robot[0], self.world.obstacle_pos[0])

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_renderer"] = None  # a window does not travel; it reopens on render()
        return state

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
