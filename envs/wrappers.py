"""Put any safefilter filter in front of a clustered dynamic environment (single or vector)."""

from __future__ import annotations

import contextlib
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorEnv, VectorWrapper
from numpy.typing import NDArray

STATUS_CODES = {"passthrough": 0, "projected": 1, "infeasible": 2}


def _authority(env: Any) -> contextlib.AbstractContextManager[None]:
    """The environment's filter-authority block (see :class:`envs.clustered.ControlAuthority`),
    or nothing for an environment without one (its action space is the filter's then)."""
    grant = getattr(env.unwrapped, "filter_authority", None)
    return grant() if grant is not None else contextlib.nullcontext()


def _learner_action(env: Any, action: Any, shape: tuple[int, ...], what: str) -> NDArray:
    """``action`` with exactly the authority the bare environment gives it: checked and
    clipped as its ``step`` does (:meth:`envs.clustered.ControlAuthority.learner_action`);
    for another environment, checked and clipped to its Box action space."""
    if action is None:  # the filter's own words for it (a ValueError and a TypeError)
        from safefilter.errors import InputTypeError

        raise InputTypeError(f"u_ref is None; pass the policy's {what}, shape {shape}.")
    take = getattr(env.unwrapped, "learner_action", None)
    if take is not None:
        return take(action, shape, what)  # type: ignore[no-any-return]
    from .clustered import check_action

    space = env.single_action_space if isinstance(env, VectorEnv) else env.action_space
    a = check_action(action, shape, what)
    if isinstance(space, gym.spaces.Box):
        a = np.clip(a, space.low.astype(float), space.high.astype(float))
    return a


class SafetyFilterWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Filters every action through ``filt(robot_state, sensed_obstacles, action)``.

    The wrapper's action space is the environment's (the learner's range), and an action
    has exactly the authority the bare environment gives it: checked as its ``step``
    checks one (numbers, not booleans; finite; the shape) and clipped to that range before
    the filter sees it. The environment receives the filter's control inside its
    ``filter_authority()`` block, so the filter may use its full range
    (``filter_action_space``) for what safety needs, and only for that.
    ``info`` gains ``u_ref`` (the policy's action, as clipped), ``u_applied``, ``filter_status``,
    ``slack``, ``safety_intervened`` (this step), and the per-episode counts
    ``interventions`` (steps the filter changed the action while some obstacle was
    constrained: :attr:`safefilter.FilterResult.safety_intervened`; a u_ref that only
    left the control set, the robot at its speed limit pushing on, is not one),
    ``projections`` (every step it changed the action, for any reason) and
    ``infeasible_steps``, and ``conflict``: on an infeasible step the rows that alone
    admit no control (:attr:`safefilter.FilterResult.conflict`; an obstacle is named by
    its place among the sensed obstacles passed, nearest first), else None. With a
    compiled filter of ``max_obstacles`` slots, only the nearest that many sensed
    obstacles are passed; ``obstacles_dropped`` counts the rest.

    Given a vector environment, this returns a :class:`SafetyFilterVectorWrapper`.
    """

    def __new__(cls, env: Any = None, filt: Any = None) -> Any:  # defaults: for unpickling
        if isinstance(env, VectorEnv):
            return SafetyFilterVectorWrapper(env, filt)
        return super().__new__(cls)

    def __init__(self, env: gym.Env, filt: Any) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, filt=filt)  # so gym can recreate it
        gym.Wrapper.__init__(self, env)
        self.filter = filt
        self._slots = getattr(filt, "max_obstacles", None)
        self.filter_shape = tuple(env.action_space.shape or (2,))
        self._state: dict[str, Any] = {}
        self.interventions = 0
        self.projections = 0
        self.infeasible_steps = 0

    def reset(self, **kwargs: Any) -> tuple[NDArray, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._state = info
        self.interventions = self.projections = self.infeasible_steps = 0
        info.update(interventions=0, projections=0, infeasible_steps=0)
        return obs, info

    def step(self, action: NDArray) -> tuple[NDArray, float, bool, bool, dict[str, Any]]:
        if not self._state:
            raise RuntimeError("call reset() before step().")
        obstacles = self._state["obstacles"]
        dropped = 0
        if self._slots is not None and len(obstacles) > self._slots:
            dropped = len(obstacles) - self._slots
            obstacles = obstacles[: self._slots]  # nearest first
        action = _learner_action(self.env, action, self.filter_shape, "action")
        result = self.filter(self._state["robot_state"], obstacles, action)
        with _authority(self.env):
            obs, reward, terminated, truncated, info = self.env.step(result.u)
        safety = result.safety_intervened
        self.interventions += safety
        self.projections += result.status != "passthrough"
        self.infeasible_steps += result.status == "infeasible"
        self._state = info
        info.update(
            u_ref=action,
            u_applied=result.u,
            filter_status=result.status,
            one_step_status=getattr(result, "one_step_status", result.status),
            plan=getattr(result, "plan", None),
            slack=result.slack,
            safety_intervened=safety,
            interventions=self.interventions,
            projections=self.projections,
            infeasible_steps=self.infeasible_steps,
            obstacles_dropped=dropped,
            conflict=result.conflict if result.status == "infeasible" else None,
        )
        return obs, float(reward), terminated, truncated, info


class SafetyFilterVectorWrapper(VectorWrapper):
    """The vector form of :class:`SafetyFilterWrapper`.

    A compiled filter (with ``batch``) filters all environments in one C call; another
    filter is called once per environment. ``info["filter_status"]`` holds codes
    0 passthrough, 1 projected, 2 infeasible, ``info["safety_intervened"]`` the step's
    safety interventions, ``info["conflict_obstacles"]`` how many obstacles each
    infeasible step's conflict holds (-1 where the step is not infeasible),
    ``info["one_step_status"]`` the codes of a predictive filter's one-step filter (its 2:
    no safe control; the filter's own codes elsewhere); the counters
    (as in :class:`SafetyFilterWrapper`) are per episode (N,) arrays.
    """

    def __init__(self, env: VectorEnv, filt: Any) -> None:
        super().__init__(env)
        self.filter = filt
        n = env.num_envs
        self.interventions = np.zeros(n, dtype=np.int64)
        self.projections = np.zeros(n, dtype=np.int64)
        self.infeasible_steps = np.zeros(n, dtype=np.int64)
        self._ended = np.zeros(n, dtype=bool)
        self._info: dict[str, Any] = {}

    def reset(self, **kwargs: Any) -> tuple[NDArray, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._info = info
        self.interventions[:] = 0
        self.projections[:] = 0
        self.infeasible_steps[:] = 0
        self._ended[:] = False
        info.update(
            interventions=self.interventions.copy(),
            projections=self.projections.copy(),
            infeasible_steps=self.infeasible_steps.copy(),
        )
        return obs, info

    def _filter(self, action: NDArray) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray]:
        """Filter the sub-environments that step now; those about to reset (their action
        is ignored) keep their action, unfiltered: their state is an episode's last, which
        the filter need not be defined at (an obstacle inside a collision, say)."""
        n = len(action)
        u, codes = action.copy(), np.zeros(n, dtype=np.int64)
        slack, safety = np.zeros(n), np.zeros(n, dtype=bool)
        sizes = np.full(n, -1, dtype=np.int64)
        self._one_step = np.zeros(n, dtype=np.int64)  # a predictive filter's one-step codes
        live = np.flatnonzero(~self._ended)
        if not len(live):
            return u, codes, slack, safety, sizes
        info = self._info
        x, obs, mask = (
            info["robot_state"][live],
            info["obstacles"][live],
            info["obstacles_mask"][live],
        )
        if hasattr(self.filter, "batch"):
            slots = self.filter.max_obstacles
            k = obs.shape[1]
            if k >= slots:
                obs, mask = obs[:, :slots], mask[:, :slots]
            else:
                obs = np.concatenate([obs, np.zeros((len(x), slots - k, 4))], axis=1)
                mask = np.concatenate([mask, np.zeros((len(x), slots - k), bool)], axis=1)
            res = self.filter.batch(x, obs, mask, action[live])
            u[live], codes[live], slack[live] = res.u, res.status_code, res.slack
            safety[live] = res.safety_intervened
            sizes[live] = res.conflict_obstacles()
            self._one_step[live] = getattr(res, "one_step_status_code", res.status_code)
            return u, codes, slack, safety, sizes
        for j, i in enumerate(live):
            r = self.filter(x[j], obs[j][mask[j]], action[i])
            u[i], codes[i], slack[i] = r.u, STATUS_CODES[r.status], r.slack
            safety[i] = r.safety_intervened
            if r.conflict is not None:
                sizes[i] = r.conflict.obstacles
            self._one_step[i] = STATUS_CODES[getattr(r, "one_step_status", r.status)]
        return u, codes, slack, safety, sizes

    def step(self, actions: NDArray) -> tuple[NDArray, NDArray, NDArray, NDArray, dict[str, Any]]:
        if not self._info:
            raise RuntimeError("call reset() before step().")
        shape = (self.num_envs, *(self.single_action_space.shape or (2,)))
        actions = _learner_action(self.env, actions, shape, "actions")
        u, codes, slack, safety, sizes = self._filter(actions)
        codes[self._ended] = 0  # these sub-environments reset now; their action is ignored
        self._one_step[self._ended] = 0
        safety[self._ended] = False
        self.interventions[self._ended] = 0
        self.projections[self._ended] = 0
        self.infeasible_steps[self._ended] = 0
        with _authority(self.env):
            obs, reward, terminated, truncated, info = self.env.step(u)
        self.interventions += safety
        self.projections += codes != 0
        self.infeasible_steps += codes == 2
        self._ended = terminated | truncated
        self._info = info
        info.update(
            u_ref=actions,
            u_applied=u,
            filter_status=codes,
            slack=slack,
            safety_intervened=safety,
            interventions=self.interventions.copy(),
            projections=self.projections.copy(),
            infeasible_steps=self.infeasible_steps.copy(),
            conflict_obstacles=sizes,
            one_step_status=self._one_step,
        )
        return obs, reward, terminated, truncated, info
