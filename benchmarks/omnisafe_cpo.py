"""Table III's CPO beside the reference library's: OmniSafe's CPO on the same environment.

Both train on ``ClusteredDynamic-v0`` without a filter, the cost being ``info["cost"]``
(1 on a collision step), with the same cost limit (0.1 collisions per episode), an
on-policy batch of 5,000 steps (ours: 5 episodes of at most 1,000, so the same only when
no episode ends early: colliding episodes are short, and ours then updates several times
as often per episode; the "steps" way updates as OmniSafe does), the same networks
(64-64 tanh policy and critics) and trust region (KL 0.01), the same seeds; everything
else is each library's own (OmniSafe's ``configs/on-policy/CPO.yaml``: observation
normalisation, initial std 1, standardised advantages, minibatched critics, ...). The
ways: our constants, ``--cpo-preset omnisafe`` (the reference constants this project
copies), that with ``--cpo-obs-normalize`` (the reference library's observation
normalisation), that with ``--cpo-episode-constraint``, ``--cpo-preset omnisafe
--cpo-batch-steps 5000`` (OmniSafe's batch in steps), that with ``--cpo-obs-normalize``
(the nearest this project comes to OmniSafe's defaults), OmniSafe itself, and OmniSafe
with CPO's exact step in place of its own where the constraint binds (:func:`exact_step`;
``--check-step`` shows how its own step differs). Each run's first ``--episodes`` episodes are
counted: success / failure (time limit) / collision %, and the mean per seed with a 95%
bootstrap interval over seeds.

OmniSafe is an optional install, kept out of the project's (it pins pandas 2.0.3 and
pulls wandb, tensorboard and its own task suite, safety-gymnasium with MuJoCo). In a
separate virtual environment::

    python -m venv /tmp/omni && /tmp/omni/bin/pip install torch==2.13.0
    /tmp/omni/bin/pip install --no-deps omnisafe==0.5.0
    /tmp/omni/bin/pip install pyyaml rich tensorboard pandas matplotlib seaborn typer \\
        moviepy wandb gdown
    /tmp/omni/bin/pip install -e '.[all]'
    /tmp/omni/bin/python benchmarks/omnisafe_cpo.py --seeds 0-9

OmniSafe imports safety-gymnasium when it is imported, although a custom environment
needs none of it; where it is not installed this script puts a stub in its place (its
``make`` raises). Without OmniSafe the script says how to install it and exits 2.

Run: python benchmarks/omnisafe_cpo.py [--seeds 0-9] [--episodes 50]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
import time
import types
from typing import Any, ClassVar

import numpy as np
import torch

from rl.config import CPOSettings, RunConfig
from rl.cpo_runner import CPOTrainer
from rl.tables import Estimate, estimate
from rl.trainer_base import environment

OUTCOMES = ("success", "failure", "collision")
WAYS = ("ours", "preset", "normalised", "episode", "steps", "nearest", "omnisafe",
        "omnisafe-exact")  # fmt: skip
"""The ways' short names (``--ways``), in the order :func:`main` runs them."""
STEPS = 5000
"""OmniSafe's batch here (its ``steps_per_epoch``; its CPO.yaml has 20,000), and the
``--cpo-batch-steps`` of the "steps" way: our CPO updating as rarely per environment step
as OmniSafe does here."""
EPISODES: list[str] = []
"""Outcomes of the OmniSafe run in progress, in episode order (its environment's log):
an outcome, or "cut" for an episode that OmniSafe's epoch boundary ended (it resets the
environment at the start of every epoch), which had neither reached the goal nor collided
by then; the summary counts it as a failure, and says how many there were."""
UPDATES: list[int] = []
"""Episodes finished when each policy update of the run in progress began (both
libraries; OmniSafe's episode cut by the update's epoch boundary is not yet among them):
the updates that can change a counted episode are those at fewer than ``--episodes``."""


def _stub_safety_gymnasium() -> None:
    """A stand-in for OmniSafe's task suite where it is not installed (see the docstring)."""
    try:
        import safety_gymnasium  # noqa: F401
    except ImportError:
        stub = types.ModuleType("safety_gymnasium")

        def make(*args: Any, **kwargs: Any) -> None:
            raise RuntimeError("safety_gymnasium is a stub here: only custom tasks run")

        stub.make = make  # type: ignore[attr-defined]
        stub.vector = types.SimpleNamespace(make=make)  # type: ignore[attr-defined]
        sys.modules["safety_gymnasium"] = stub


def _register() -> None:
    """OmniSafe's environment interface (a CMDP) over this project's environment."""
    from gymnasium import spaces
    from omnisafe.envs.core import CMDP, env_register

    @env_register
    class ClusteredCMDP(CMDP):  # type: ignore[misc]
        _support_envs: ClassVar[list[str]] = ["ClusteredDynamic-v0"]
        need_auto_reset_wrapper = True
        need_time_limit_wrapper = False  # the environment truncates at 1,000 steps itself
        _num_envs = 1
        _metadata: ClassVar[dict[str, Any]] = {}

        def __init__(self, env_id: str, **kwargs: Any) -> None:
            self._env, self._max_action = environment(RunConfig(variant="CPO"))
            self._observation_space = self._env.observation_space
            self._action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
            self._seed: int | None = None
            self._running = False  # an episode is under way
            self.env_spec_log: dict[str, Any] = {}

        def step(self, action: torch.Tensor):  # type: ignore[no-untyped-def]
            a = np.clip(action.detach().cpu().numpy().astype(np.float64), -1.0, 1.0)
            obs, r, terminated, truncated, info = self._env.step(a * self._max_action)
            if terminated or truncated:
                hit = info["collision"]
                EPISODES.append("collision" if hit else "success" if info["success"] else "failure")
                self._running = False
            t = torch.as_tensor
            return (
                t(obs, dtype=torch.float32), t(float(r)), t(float(info["cost"])),
                t(bool(terminated)), t(bool(truncated)), {},
            )  # fmt: skip

        def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):  # type: ignore[no-untyped-def]
            if self._running:  # an epoch boundary cut the episode short
                EPISODES.append("cut")
            seed = self._seed if seed is None else seed
            self._seed = None  # the run's seed seeds the first episode only, as ours
            obs, _ = self._env.reset(seed=seed)
            self._running = True
            return torch.as_tensor(obs, dtype=torch.float32), {}

        def set_seed(self, seed: int) -> None:
            self._seed = seed

        def render(self) -> Any:
            return None

        def close(self) -> None:
            self._env.close()

        @property
        def max_episode_steps(self) -> int:
            return 1000

        def spec_log(self, logger: Any) -> None:
            pass


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out.get(k, {}), v) if isinstance(v, dict) else v
    return out


def _settings(pairs: list[str]) -> dict[str, Any]:
    """``group.key=value`` pairs (values read as YAML scalars) as OmniSafe's nested config."""
    import yaml

    out: dict[str, Any] = {}
    for pair in pairs:
        path, _, value = pair.partition("=")
        keys = path.split(".")
        d = out
        for k in keys[:-1]:
            d = d.setdefault(k, {})
        d[keys[-1]] = yaml.safe_load(value)
    return out


def omnisafe_run(seed: int, episodes: int, extra: dict[str, Any] | None = None) -> list[str]:
    """OmniSafe's CPO for at least ``episodes`` episodes (``extra``: more of its settings,
    nested as its YAML); their outcomes."""
    import omnisafe
    from omnisafe.algorithms.on_policy.second_order.cpo import CPO as OmniCPO

    EPISODES.clear()
    UPDATES.clear()
    theirs = OmniCPO._update_actor

    def update_actor(self: Any, *args: Any, **kwargs: Any) -> None:
        UPDATES.append(sum(e != "cut" for e in EPISODES))
        theirs(self, *args, **kwargs)

    OmniCPO._update_actor = update_actor
    with tempfile.TemporaryDirectory() as logs:
        agent = omnisafe.Agent(
            "CPO", "ClusteredDynamic-v0",
            custom_cfgs=_merge({
                "seed": seed,
                "train_cfgs": {"total_steps": 1000 * episodes + STEPS, "torch_threads": 1,
                               "device": "cpu", "vector_env_nums": 1, "parallel": 1},
                "algo_cfgs": {"steps_per_epoch": STEPS, "target_kl": 0.01, "cost_limit": 0.1},
                "model_cfgs": {"actor": {"hidden_sizes": [64, 64], "activation": "tanh"},
                               "critic": {"hidden_sizes": [64, 64], "activation": "tanh"}},
                "logger_cfgs": {"use_wandb": False, "use_tensorboard": False,
                                "log_dir": logs, "save_model_freq": 10**9},
            }, extra or {}),
        )  # fmt: skip
        try:
            with open(os.devnull, "w") as quiet, contextlib.redirect_stdout(quiet):
                agent.learn()  # its own progress tables, every epoch
        finally:
            OmniCPO._update_actor = theirs
    return EPISODES[:episodes]


@contextlib.contextmanager
def exact_step() -> Any:
    """OmniSafe's CPO with CPO's own step where the constraint binds or may bind (its
    cases 1 and 2): lambda and nu from the dual this project solves (``rl.cpo.CPO._dual``,
    on OmniSafe's own q, r, s, c and KL bound) in place of its ``_step_direction``'s;
    everything else (its other cases, line search, critics, constants) is OmniSafe's."""
    from omnisafe.algorithms.on_policy.second_order.cpo import CPO as OmniCPO

    from rl.cpo import CPO

    theirs = OmniCPO._step_direction

    def step(self: Any, optim_case: int, xHx: Any, x: Any, A: Any, B: Any, q: Any, p: Any,  # noqa: N803
             r: Any, s: Any, ep_costs: Any) -> tuple[torch.Tensor, ...]:  # fmt: skip
        if optim_case not in (1, 2):
            return theirs(self, optim_case, xHx, x, A, B, q, p, r, s, ep_costs)
        kl = self._cfgs.algo_cfgs.target_kl
        lam, nu = CPO._dual(float(q), float(r), float(s), float(ep_costs), kl)
        return (x - nu * p) / lam, torch.tensor(lam), torch.tensor(nu)

    OmniCPO._step_direction = step
    try:
        yield
    finally:
        OmniCPO._step_direction = theirs


def ours(
    seed: int,
    episodes: int,
    preset: str,
    obs_normalize: bool = False,
    episode: bool = False,
    batch_steps: int = 0,
) -> list[str]:
    """This project's CPO (Table III's runner, no records written) for ``episodes``."""
    settings = CPOSettings(
        preset=preset, obs_normalize=obs_normalize, episode_constraint=episode,
        batch_steps=batch_steps,
    )  # fmt: skip
    trainer = CPOTrainer(RunConfig(variant="CPO", seed=seed, cpo=settings))
    UPDATES.clear()
    update = trainer.agent.update

    def counted(batch: Any) -> None:
        UPDATES.append(trainer.episode + 1)  # called at the end of that episode
        update(batch)

    trainer.agent.update = counted  # type: ignore[method-assign]
    return [trainer.run_episode()["outcome"] for _ in range(episodes)]


def summary(runs: dict[int, list[str]]) -> dict[str, Estimate]:
    """Per outcome: the mean over seeds of its % of the episodes, with a 95% interval (a
    "cut" episode counts as a failure; ``"cut"``: the % of them)."""
    out = {}
    for o in (*OUTCOMES, "cut"):
        hit = (o, "cut") if o == "failure" else (o,)
        out[o] = estimate(
            [100.0 * float(np.mean([e in hit for e in eps])) for eps in runs.values()]
        )
    return out


def step_check(instances: int = 200, delta: float = 0.01) -> dict[str, int]:
    """OmniSafe's own CPO step (``CPO._determine_case`` and ``_step_direction``, called on
    q, r, s, c of random instances) and ours (``rl.cpo.CPO._dual``) against the optimum
    of the subproblem both mean to solve, where the constraint binds or may bind (OmniSafe's
    cases 1 and 2). Counts the instances each gets right (to 1e-4) and how often
    OmniSafe's step breaks the linearised constraint."""
    _stub_safety_gymnasium()
    from omnisafe.algorithms.on_policy.second_order.cpo import CPO as OmniCPO

    from rl.cpo import CPO, random_subproblem, subproblem_optimum

    me = types.SimpleNamespace(
        _cfgs=types.SimpleNamespace(algo_cfgs=types.SimpleNamespace(target_kl=delta)),
        _logger=types.SimpleNamespace(log=lambda *a, **k: None),
    )
    rng = np.random.default_rng(0)
    counts = {"instances": 0, "ours right": 0, "omnisafe right": 0, "omnisafe infeasible": 0}
    while counts["instances"] < instances:
        p = random_subproblem(rng)
        g, b, c, hess, v, w = (p[k] for k in ("g", "b", "c", "hess", "v", "w"))
        q, r, s = p["q"], p["r"], p["s"]
        t = {k: torch.tensor(x, dtype=torch.float64) for k, x in
             {"g": g, "b": b, "v": v, "w": w, "q": q, "r": r, "s": s, "c": c}.items()}  # fmt: skip
        case, a_, b_ = OmniCPO._determine_case(me, t["b"], t["c"], t["q"], t["r"], t["s"])
        if case not in (1, 2):
            continue  # recovery, or the whole trust region feasible: no dual to solve
        want = subproblem_optimum(g, b, c, hess, delta)
        if want is None:
            continue
        counts["instances"] += 1
        theirs = OmniCPO._step_direction(me, case, t["q"], t["v"], a_, b_, t["q"], t["w"],
                                         t["r"], t["s"], t["c"])[0].numpy()  # fmt: skip
        lam, nu = CPO._dual(q, r, s, c, delta)
        counts["ours right"] += bool(np.allclose((v - nu * w) / lam, want, atol=1e-4))
        counts["omnisafe right"] += bool(np.allclose(theirs, want, atol=1e-4))
        counts["omnisafe infeasible"] += bool(b @ theirs + c > 1e-6)
    print(f"CPO's subproblem on {instances} random instances where the constraint binds or "
          f"may bind: ours right in {counts['ours right']}, OmniSafe's step right in "
          f"{counts['omnisafe right']} (and breaking the linearised constraint in "
          f"{counts['omnisafe infeasible']})")  # fmt: skip
    return counts


def _exact(seed: int, episodes: int, settings: dict[str, Any]) -> list[str]:
    with exact_step():
        return omnisafe_run(seed, episodes, settings)


def _seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def main(
    seeds: list[int], episodes: int, only: list[str] | None = None, extra: list[str] = ()
) -> dict[str, dict[str, Estimate]]:
    try:
        _stub_safety_gymnasium()
        import omnisafe  # noqa: F401
    except ImportError:
        print(__doc__.split("Run:")[0].split("OmniSafe is an optional")[1], file=sys.stderr)
        raise SystemExit("omnisafe is not installed here: see above (exit 2)") from None
    _register()
    torch.set_num_threads(1)
    settings = _settings(list(extra))
    omni = "OmniSafe 0.5 CPO" + (f" ({', '.join(extra)})" if extra else "")
    ways = {
        "ours (rl.cpo.CPOConfig)": lambda s: ours(s, episodes, "ours"),
        "ours, --cpo-preset omnisafe": lambda s: ours(s, episodes, "omnisafe"),
        "ours, --cpo-preset omnisafe --cpo-obs-normalize": lambda s: ours(
            s, episodes, "omnisafe", obs_normalize=True
        ),
        "ours, --cpo-preset omnisafe --cpo-obs-normalize --cpo-episode-constraint": lambda s: ours(
            s, episodes, "omnisafe", obs_normalize=True, episode=True
        ),
        f"ours, --cpo-preset omnisafe --cpo-batch-steps {STEPS}": lambda s: ours(
            s, episodes, "omnisafe", batch_steps=STEPS
        ),
        f"ours, --cpo-preset omnisafe --cpo-obs-normalize --cpo-batch-steps {STEPS}": lambda s: (
            ours(s, episodes, "omnisafe", obs_normalize=True, batch_steps=STEPS)
        ),
        omni: lambda s: omnisafe_run(s, episodes, settings),
        f"{omni}, CPO's exact step (rl.cpo.CPO._dual) in its cases 1-2": lambda s: _exact(
            s, episodes, settings
        ),
    }
    keys = dict(zip(WAYS, ways, strict=True))
    if only:
        ways = {keys[k]: ways[keys[k]] for k in only}
    results = {}
    print(f"| CPO, seeds {seeds[0]}-{seeds[-1]}, first {episodes} episodes | "
          "success % | failure % | collision % | of them cut % | updates in them "
          "| seconds |")  # fmt: skip
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name, fn in ways.items():
        start = time.perf_counter()
        runs, updates = {}, []
        for s in seeds:
            runs[s] = fn(s)
            updates.append(sum(n < episodes for n in UPDATES))
            print(f"  {name}, seed {s}: {runs[s].count('collision')} collisions, "
                  f"{updates[-1]} updates before episode {episodes}", file=sys.stderr)  # fmt: skip
        results[name] = summary(runs)
        cells = " | ".join(e.fmt() for e in results[name].values())
        print(f"| {name} | {cells} | {estimate(updates).fmt()} | "
              f"{time.perf_counter() - start:.0f} |", flush=True)  # fmt: skip
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", default="0-9", help="seeds, as 0-9 or 0,3,5 (0-9)")
    parser.add_argument("--episodes", type=int, default=50, help="episodes counted (50)")
    parser.add_argument(
        "--ways", nargs="+",
        choices=WAYS, help=f"which to run (default: all {len(WAYS)})",
    )  # fmt: skip
    parser.add_argument(
        "--set", dest="extra", nargs="+", default=[], metavar="GROUP.KEY=VALUE",
        help="more OmniSafe settings, e.g. algo_cfgs.obs_normalize=false",
    )  # fmt: skip
    parser.add_argument(
        "--check-step", action="store_true",
        help="only compare OmniSafe's CPO step and ours with the subproblem's optimum",
    )  # fmt: skip
    a = parser.parse_args()
    if a.check_step:
        step_check()
    else:
        main(_seeds(a.seeds), a.episodes, a.ways, a.extra)
