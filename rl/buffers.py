"""Replay buffers that keep ``terminated`` and ``truncated`` apart.

A collision or the goal terminates: its target does not bootstrap. The time limit
truncates: it does (the state after it is no different from any other).
"""

from __future__ import annotations

import numpy as np
import torch

from .td3 import Batch


class ReplayBuffer:
    """A ring buffer of transitions (float32), sampled uniformly with a given Generator."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be positive; got {capacity}.")
        self.capacity, self.size, self.ptr = int(capacity), 0, 0
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.act = np.zeros((capacity, act_dim), np.float32)
        self.reward = np.zeros((capacity, 1), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.terminated = np.zeros((capacity, 1), np.float32)
        self.truncated = np.zeros((capacity, 1), np.float32)

    _FIELDS = ("obs", "act", "reward", "next_obs", "terminated", "truncated")

    def add(
        self,
        obs: np.ndarray,
        act: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        truncated: bool,
    ) -> None:
        i = self.ptr
        self.obs[i], self.act[i], self.reward[i] = obs, act, reward
        self.next_obs[i], self.terminated[i], self.truncated[i] = next_obs, terminated, truncated
        self.ptr = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def indices(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return rng.integers(0, self.size, size=n)

    def take(self, idx: np.ndarray, device: torch.device) -> Batch:
        on_cpu = torch.device(device).type == "cpu"

        def t(a: np.ndarray) -> torch.Tensor:  # np.take: a[idx] without fancy indexing's cost
            rows = np.take(a, idx, axis=0)
            return torch.from_numpy(rows) if on_cpu else torch.as_tensor(rows, device=device)

        return Batch(t(self.obs), t(self.act), t(self.reward), t(self.next_obs), t(self.terminated))

    def sample(self, n: int, rng: np.random.Generator, device: torch.device) -> Batch:
        return self.take(self.indices(n, rng), device)

    def state_dict(self) -> dict[str, object]:
        """The filled part as tensors (loadable with ``torch.load(weights_only=True)``)."""
        out: dict[str, object] = {"capacity": self.capacity, "size": self.size, "ptr": self.ptr}
        for name in self._FIELDS:
            out[name] = torch.from_numpy(getattr(self, name)[: self.size].copy())
        return out

    def load_state_dict(self, state: dict) -> None:
        if int(state["capacity"]) != self.capacity:
            raise ValueError(
                f"checkpoint buffer capacity {state['capacity']} != {self.capacity}; "
                "resume with the configuration the run was started with."
            )
        self.size, self.ptr = int(state["size"]), int(state["ptr"])
        for name in self._FIELDS:
            getattr(self, name)[: self.size] = state[name].numpy()


def concat(a: Batch, b: Batch) -> Batch:
    """Two batches as one (LfD's mixed batch)."""
    return Batch(*(torch.cat([getattr(a, f), getattr(b, f)]) for f in Batch.__dataclass_fields__))
