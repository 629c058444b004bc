"""The learner's and the run's constants, as frozen dataclasses with the paper's defaults.

Every default is a number from ``docs/reference-setup.md`` (the authors'
implementation); where that file is silent, the field's docstring says what we chose.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any


@dataclass(frozen=True)
class TD3Config:
    """TD3 (Fujimoto et al. 2018) as the paper's authors configured it."""

    hidden: int = 256
    """Units in each of the two hidden layers of the actor and of each critic (ReLU)."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 3e-4
    """Adam learning rate of the twin critics."""
    discount: float = 0.99
    """Discount factor gamma."""
    tau: float = 0.005
    """Polyak rate of the target networks."""
    policy_noise: float = 0.2
    """Target policy smoothing noise, as a fraction of the policy's action range."""
    noise_clip: float = 0.5
    """Clip of the smoothing noise, as a fraction of the action range."""
    policy_delay: int = 2
    """Critic updates per actor (and target) update."""
    batch_size: int = 256
    """Transitions per update."""
    exploration_noise: float = 0.4
    """Std of the Gaussian exploration noise, as a fraction of the action range."""
    learning_starts: int = 1024
    """Updates start once the buffer holds more than this many transitions; one update
    per environment step after that. Before, the (untrained) actor acts, with noise."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity (transitions)."""
    bootstrap_terminal: bool = False
    """Bootstrap the TD target through terminal transitions too (``r + gamma min Q'``
    whatever ``terminated`` says), as the authors' code does; False is standard TD3 (the
    target stops at a collision or the goal). An ablation option (see results/README.md)."""
    absolute_target_noise: bool = False
    """Target policy smoothing noise (and its clip) in the environment's units, as the
    authors' code has it (std 0.2 against actions of +-0.005, so nearly every target
    action is clipped to a corner); False: fractions of the action range, as TD3's paper
    states them. An ablation option."""

    ABLATIONS = ("bootstrap_terminal", "absolute_target_noise")
    """Fields hashed only when set, so the runs before them keep their config hashes."""


@dataclass(frozen=True)
class CPOSettings:
    """The CPO baseline's options (Table III), with the values we used."""

    cost_limit: float = 0.1
    """Expected collisions per episode allowed (the cost is ``info["cost"]``, 1 on a
    collision step, so this is the tolerated collision rate)."""
    episodes_per_update: int = 5
    """Episodes per policy update (the on-policy batch: up to 5000 environment steps)."""
    batch_steps: int = 0
    """When > 0, the on-policy batch is instead whole episodes of at least this many
    environment steps together, as the reference library counts it (its
    ``steps_per_epoch``: 20,000 in its CPO.yaml; it also cuts the episode under way at the
    boundary, which this does not). With short (colliding) episodes this updates far less
    often per episode than ``episodes_per_update``. Hashed only when > 0."""
    max_kl: float = 0.01
    """Trust-region size."""
    hidden: int = 64
    """Hidden units of the policy and the two value functions."""
    preset: str = "ours"
    """The rest of CPO's constants: "ours" (:class:`rl.cpo.CPOConfig`'s defaults) or
    "omnisafe", the reference library's where they differ and are read unambiguously from
    its source (PKU-Alignment/omnisafe, ``GaussianLearningActor`` and
    ``configs/on-policy/CPO.yaml``): initial log std 0 (std 1) instead of -0.5, cost
    advantages standardised (divided by their std) as the reward's are, GAE lambda 0.95
    instead of 0.97, 15 conjugate-gradient iterations instead of 10. Its observation
    normalisation is an option of its own (``obs_normalize``); its critic schedule (10
    epochs of minibatches of 128, gradient clip 40, L2 0.001) and learning-rate decay are
    not reproduced. Hashed only when not "ours"."""

    obs_normalize: bool = False
    """Standardise observations by their running statistics (:class:`rl.cpo.ObsNormalizer`)
    for the policy and the value functions, as the reference library does by default
    (``obs_normalize: True`` in its CPO.yaml); with the "omnisafe" preset, the nearest
    this project comes to that library's defaults. Hashed only when True."""

    episode_constraint: bool = False
    """CPO's constraint ``c = J_C - limit`` in per-episode units against its per-step
    surrogate, as the reference library computes it (``rl.cpo.CPOConfig``); False (ours):
    per step. Hashed only when True."""

    PRESETS = ("ours", "omnisafe")
    OPTIONS = {"obs_normalize": ("obsnorm", "obs normalised"),
               "episode_constraint": ("epcost", "episode constraint")}  # fmt: skip
    """The on/off options: each one's records-folder tag and table-row label."""

    def __post_init__(self) -> None:
        if self.preset not in self.PRESETS:
            raise ValueError(f"CPO preset must be one of {self.PRESETS}; got {self.preset!r}.")
        if self.batch_steps < 0:
            raise ValueError(
                f"CPO batch_steps must be >= 0 (0: {self.episodes_per_update} episodes per "
                f"update); got {self.batch_steps}."
            )


@dataclass(frozen=True)
class RunConfig:
    """One run: one learning variant, one seed, trained from scratch.

    Everything that changes what a run computes is here, and hashed into
    :meth:`config_hash`; when to stop is not (a run trained for Table I continues into
    Table II unchanged).
    """

    variant: str = "SSA+RL"
    """One of :data:`rl.variants.VARIANTS` (the paper's names, e.g. "LfD+SSA+RL")."""
    seed: int = 0
    """Seeds the networks, the noise, the buffers' sampling and the environment."""
    robot_model: str = "one_step"
    """The filter's model of the robot: "one_step" (x_dot = (v + u, u), the authors'
    filter, used for the tables) or "continuous" (x_dot = (v, u))."""
    filter_slots: int = 8
    """Obstacle slots of the compiled filter (the nearest sensed obstacles are passed)."""
    td3: TD3Config = field(default_factory=TD3Config)
    """The learner."""
    psn_std: float = 0.1
    """PSN: std of the noise added to every actor weight at each episode start."""
    rnd_hidden: int = 128
    """RND: units of the two hidden layers of the target and the predictor."""
    rnd_out: int = 64
    """RND: output size of the target and predictor (the reference does not state it)."""
    rnd_lr: float = 3e-4
    """RND: Adam learning rate of the predictor (trained on each update's batch)."""
    lfd_fraction: float = 0.4
    """LfD: share of every batch drawn from the demonstration buffer..."""
    lfd_min: int = 128
    """...once it holds more than this many transitions."""
    lfd_buffers: str = "disjoint"
    """LfD: where a transition the filter acted on goes. "disjoint" (the paper's and the
    authors'): only to the demonstration buffer, with the filter's action; "both" (what
    this project did before; the committed LfD records used it): to the main buffer with
    the policy's action as well. Hashed for LfD runs only, and "both" not at all (so the
    earlier runs keep their hashes)."""
    max_episode_steps: int = 1000
    """The environment's time limit (a truncation, not a terminal state)."""
    index_k: float = 1.0
    """The gain k of the distance index phi = d_min^2 - d^2 - k d_dot behind SSA, adapted
    SSA, the CBF with phi and the shield (1, the paper's; 4 is the strongest candidate
    ``python -m verify synthesize`` left unrefuted on the paper's bounds). Hashed only
    when not 1, so the paper's runs keep their hashes."""
    cpo: CPOSettings = field(default_factory=lambda: CPOSettings())
    """CPO's options (used by the CPO variant only, and hashed only for it)."""
    trainer: str = "single"
    """Which code trains the run: "single" (:class:`rl.runner.Trainer`, one run per
    process, the readable reference) or "population" (:mod:`rl.population`: many runs
    in one process, their networks stacked). The two compute the same algorithm with
    different kernels, so their numbers differ; a run is resumed by the trainer that
    started it. Hashed only when not "single"."""
    dtype: str = "float32"
    """The population's precision: "float32" (torch's kernels), "bfloat16" (the hidden
    layers in bfloat16; see :mod:`rl.stacked`) or "portable" (float32 in the toolkit's own
    kernels, the same bits on every x86-64 CPU; see :mod:`rl.portable`). Hashed only when
    not "float32"."""

    TRAINERS = ("single", "population")
    DTYPES = ("float32", "bfloat16", "portable")

    def __post_init__(self) -> None:
        if self.trainer not in self.TRAINERS:
            raise ValueError(f"trainer must be one of {self.TRAINERS}; got {self.trainer!r}.")
        if self.lfd_buffers not in ("disjoint", "both"):
            raise ValueError(f"lfd_buffers must be 'disjoint' or 'both'; got {self.lfd_buffers!r}.")
        if "lfd" not in self.variant.lower():  # meaningless without LfD: one value
            object.__setattr__(self, "lfd_buffers", "disjoint")
        if self.dtype not in self.DTYPES:
            raise ValueError(f"dtype must be one of {self.DTYPES}; got {self.dtype!r}.")
        if self.dtype != "float32" and self.trainer != "population":
            raise ValueError(
                f"dtype {self.dtype!r} needs trainer='population' (the single trainer is "
                "float32 only)."
            )
        if self.dtype == "portable" and "rnd" in self.variant.lower():
            raise ValueError(
                f"{self.variant} trains its RND predictor with torch's kernels, whose bits "
                "depend on the CPU: the portable precision cannot promise its records; use "
                "dtype 'float32' for it."
            )
        if self.trainer == "population" and self.variant.replace(" ", "").upper() == "CPO":
            raise ValueError("CPO trains one run per process: use trainer='single' for it.")

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        if self.variant != "CPO":
            del out["cpo"]  # what a TD3 run computes does not depend on it
        else:
            if out["cpo"]["preset"] == "ours":
                del out["cpo"]["preset"]  # the CPO runs before the option keep their hashes
            for name in (*CPOSettings.OPTIONS, "batch_steps"):
                if not out["cpo"][name]:
                    del out["cpo"][name]  # and before these
        if self.index_k == 1.0:
            del out["index_k"]  # the paper's index: the hash it always had
        for name in TD3Config.ABLATIONS:
            if not getattr(self.td3, name):
                del out["td3"][name]  # the standard learner: the hash it always had
        for name, default in (("trainer", "single"), ("dtype", "float32")):
            if out[name] == default:
                del out[name]  # the single trainer's runs keep the hashes they had
        if out["lfd_buffers"] == "both" or "lfd" not in self.variant.lower():
            del out["lfd_buffers"]  # the runs before the option keep their hashes
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunConfig:
        data = dict(data)
        data["td3"] = TD3Config(**data.get("td3", {}))
        data["cpo"] = CPOSettings(**data.get("cpo", {}))
        if "lfd" in str(data.get("variant", "")).lower():
            data.setdefault("lfd_buffers", "both")  # an LfD config written before the option
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown RunConfig fields {unknown}; known: {sorted(known)}.")
        return cls(**data)

    def config_hash(self) -> str:
        """SHA-256 (16 hex digits) of the canonical JSON of every field."""
        blob = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def with_seed(self, seed: int) -> RunConfig:
        return replace(self, seed=seed)


@dataclass(frozen=True)
class StopRule:
    """When a run stops. Not part of the run's identity: a run may be continued under a
    longer rule (the Table I run becomes the Table II run)."""

    min_episodes: int = 50
    """Train at least this many episodes (the safety protocol's 50)."""
    until_threshold: bool = False
    """Then keep training until the mean reward of the last ``window`` episodes reaches
    ``threshold`` (the efficiency protocol), at most ``max_episodes`` episodes."""
    threshold: float = 1900.0
    """The efficiency threshold on the windowed mean episode reward."""
    window: int = 20
    """Episodes in the efficiency window."""
    max_episodes: int = 1000
    """The efficiency protocol's cap; a run that reaches it "did not reach" the threshold."""

    def done(self, rewards: list[float]) -> bool:
        """Whether a run with these episode rewards (in order) has finished."""
        n = len(rewards)
        if n < self.min_episodes:
            return False
        if not self.until_threshold:
            return True
        return n >= self.max_episodes or threshold_episode(rewards, self) is not None


def threshold_episode(rewards: list[float], rule: StopRule) -> int | None:
    """The first episode count n >= window whose last ``window`` rewards average at least
    ``threshold``, or None."""
    w = rule.window
    total = sum(rewards[:w])
    for n in range(w, len(rewards) + 1):
        if n > w:
            total += rewards[n - 1] - rewards[n - 1 - w]
        if total / w >= rule.threshold - 1e-9:
            return n
    return None
