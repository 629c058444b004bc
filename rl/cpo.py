"""Constrained policy optimization (Achiam, Held, Tamar and Abbeel 2017).

Each update solves, for the policy's parameters theta, the trust-region problem::

    maximize_d   g^T d
    subject to   1/2 d^T H d <= delta          (H: the Fisher matrix, the KL's Hessian)
                 c + b^T d <= 0                (c = J_C - limit, linearised cost)

with ``g`` and ``b`` the gradients of the reward and cost surrogates, by its dual: with
``v = H^-1 g`` and ``w = H^-1 b`` (conjugate gradient on Fisher-vector products),
``q = g^T v``, ``r = g^T w``, ``s = b^T w``, the step is ``d = (v - nu w) / lam`` for the
minimiser (lam, nu >= 0) of the dual. When no step inside the trust region can satisfy
the constraint (c > 0 and c^2 / s > 2 delta) it takes the recovery step
``d = -sqrt(2 delta / s) w``, which decreases the cost fastest. A backtracking line search
then enforces the KL bound and the cost constraint on the sampled surrogates.
Advantages come from GAE for the reward and the cost separately.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.distributions import Normal


@dataclass(frozen=True)
class CPOConfig:
    """CPO's constants; the defaults are the usual ones of the CPO paper's experiments."""

    hidden: int = 64
    """Units of the two tanh hidden layers of the policy and the value functions."""
    gamma: float = 0.99
    """Discount of the reward and the cost."""
    lam: float = 0.97
    """GAE lambda, for both advantages."""
    max_kl: float = 0.01
    """Trust region: the largest mean KL between successive policies."""
    cost_limit: float = 1.0
    """Expected cost per episode allowed (collisions per episode for the environment)."""
    damping: float = 0.1
    """Added to the Fisher-vector product, for a well-posed conjugate gradient."""
    cg_iters: int = 10
    """Conjugate gradient iterations."""
    backtrack_iters: int = 15
    """Line-search halvings (by ``backtrack_coeff``) before the step is rejected."""
    backtrack_coeff: float = 0.8
    """Line-search shrink factor."""
    vf_lr: float = 1e-3
    """Adam learning rate of the two value functions."""
    vf_iters: int = 80
    """Value-function gradient steps per update, on the whole batch."""
    init_log_std: float = -0.5
    """Initial log standard deviation of the Gaussian policy (normalised actions)."""
    standardize_cost_adv: bool = False
    """Divide the cost advantages by their standard deviation (after centring them), as
    the reward advantages are; False: centred only."""
    obs_normalize: bool = False
    """Feed the policy and the value functions observations standardised by their running
    mean and standard deviation (:class:`ObsNormalizer`), as OmniSafe does by default."""
    episode_constraint: bool = False
    """The linearised constraint's ``c = J_C - limit`` in per-episode units, as OmniSafe
    has it (its ``ep_costs``), beside a surrogate gradient ``b`` of per-step advantages;
    False: ``c`` divided by the mean episode length, in the surrogate's per-step units."""

    @classmethod
    def preset(cls, name: str, **fields: Any) -> CPOConfig:
        """The constants of a preset (see :attr:`rl.config.CPOSettings.preset`)."""
        if name == "omnisafe":
            fields = {"init_log_std": 0.0, "standardize_cost_adv": True, "lam": 0.95,
                      "cg_iters": 15, **fields}  # fmt: skip
        elif name != "ours":
            raise ValueError(f"unknown CPO preset {name!r}; choose 'ours' or 'omnisafe'.")
        return cls(**fields)


class ObsNormalizer:
    """Running standardisation of observations, updated by each one it is given.

    The statistics are pooled over every observation so far (Chan, Golub and LeVeque's
    update, in float64) and include the one being normalised; the first is returned as it
    is; the standard deviation is floored at ``floor`` (so a nearly constant feature is
    not blown up). These are the semantics of OmniSafe's ``Normalizer`` on one
    environment, whose floor is 0.01.
    """

    def __init__(self, dim: int, floor: float = 1e-2) -> None:
        self.floor = floor
        self.count = 0
        self.mean = np.zeros(dim)
        self.sumsq = np.zeros(dim)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float64)
        self.count += 1
        delta = x - self.mean
        self.mean = self.mean + delta / self.count
        self.sumsq = self.sumsq + delta * (x - self.mean)
        if self.count <= 1:
            return x
        std = np.maximum(np.sqrt(self.sumsq / (self.count - 1)), self.floor)
        return (x - self.mean) / std

    def state(self) -> dict[str, Any]:
        """As tensors (a checkpoint loads with ``weights_only``), bit for bit."""
        return {
            "count": self.count,
            "mean": torch.from_numpy(self.mean.copy()),
            "sumsq": torch.from_numpy(self.sumsq.copy()),
        }

    def load(self, state: dict[str, Any]) -> None:
        self.count = int(state["count"])
        self.mean = np.asarray(state["mean"], dtype=np.float64).copy()
        self.sumsq = np.asarray(state["sumsq"], dtype=np.float64).copy()


def conjugate_gradient(
    avp: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor, iters: int, tol: float = 1e-10
) -> torch.Tensor:
    """Approximately solve ``A x = b`` for symmetric positive definite ``A`` given by
    its products ``avp(v) = A v``; stops once the residual is ``tol`` times ``|b|``."""
    x = torch.zeros_like(b)
    r, p = b.clone(), b.clone()
    rr = r @ r
    stop = tol * tol * rr
    for _ in range(iters):
        ap = avp(p)
        alpha = rr / (p @ ap)
        x += alpha * p
        r -= alpha * ap
        rr_new = r @ r
        if rr_new <= stop:
            break
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


def _mlp(inputs: int, hidden: int, outputs: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(inputs, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(),
        nn.Linear(hidden, outputs),
    )  # fmt: skip


class GaussianPolicy(nn.Module):
    """A diagonal Gaussian over normalised actions: an MLP mean and a learned log std."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, init_log_std: float) -> None:
        super().__init__()
        self.mean = _mlp(obs_dim, hidden, act_dim)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))

    def dist(self, obs: torch.Tensor) -> Normal:
        return Normal(self.mean(obs), self.log_std.exp())


def discounted(x: np.ndarray, factor: float) -> np.ndarray:
    """``y_t = x_t + factor y_{t+1}`` (backwards)."""
    out = np.zeros_like(x, dtype=np.float64)
    acc = 0.0
    for t in range(len(x) - 1, -1, -1):
        acc = x[t] + factor * acc
        out[t] = acc
    return out


def gae(rewards: np.ndarray, values: np.ndarray, last: float, gamma: float, lam: float):  # type: ignore[no-untyped-def]
    """GAE advantages and value targets of one trajectory; ``last`` is the value after
    it (0 after a terminal state, V(s_T) after a time-limit truncation)."""
    v = np.append(values, last)
    deltas = rewards + gamma * v[1:] - v[:-1]
    adv = discounted(deltas, gamma * lam)
    return adv, adv + values


@dataclass
class Batch:
    """One update's on-policy data, flattened over its trajectories."""

    obs: torch.Tensor
    act: torch.Tensor
    logp: torch.Tensor
    adv_r: torch.Tensor
    adv_c: torch.Tensor
    ret_r: torch.Tensor
    ret_c: torch.Tensor
    episode_cost: float
    """Mean cost per finished episode, the estimate of J_C."""
    episode_length: float
    """Mean length of the batch's episodes (to put c in per-step units)."""


class CPO:
    """Policy, reward and cost value functions, and the constrained trust-region update."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: CPOConfig) -> None:
        self.cfg = cfg
        self.policy = GaussianPolicy(obs_dim, act_dim, cfg.hidden, cfg.init_log_std)
        self.v_r = _mlp(obs_dim, cfg.hidden, 1)
        self.v_c = _mlp(obs_dim, cfg.hidden, 1)
        self.vf_opt = torch.optim.Adam(
            [*self.v_r.parameters(), *self.v_c.parameters()], lr=cfg.vf_lr
        )

    @torch.no_grad()
    def act(
        self, obs: np.ndarray, generator: torch.Generator
    ) -> tuple[np.ndarray, float, float, float]:
        """(action sampled from the policy, its log-probability, V_r(obs), V_c(obs))."""
        x = torch.as_tensor(obs, dtype=torch.float32).reshape(1, -1)
        d = self.policy.dist(x)
        a = d.mean + d.stddev * torch.randn(d.mean.shape, generator=generator)
        logp = d.log_prob(a).sum()
        return a[0].numpy().astype(np.float64), float(logp), float(self.v_r(x)), float(self.v_c(x))

    @torch.no_grad()
    def values(self, obs: np.ndarray) -> tuple[float, float]:
        x = torch.as_tensor(obs, dtype=torch.float32).reshape(1, -1)
        return float(self.v_r(x)), float(self.v_c(x))

    # -- the update -----------------------------------------------------------------
    def _flat(self) -> torch.Tensor:
        return torch.cat([p.data.reshape(-1) for p in self.policy.parameters()])

    def _set(self, flat: torch.Tensor) -> None:
        i = 0
        for p in self.policy.parameters():
            n = p.numel()
            p.data.copy_(flat[i : i + n].reshape(p.shape))
            i += n

    def _grad(
        self, y: torch.Tensor, create_graph: bool = False, retain_graph: bool = False
    ) -> torch.Tensor:
        grads = torch.autograd.grad(
            y, list(self.policy.parameters()), create_graph=create_graph,
            retain_graph=retain_graph or create_graph,
        )  # fmt: skip
        return torch.cat([g.reshape(-1) for g in grads])

    def update(self, b: Batch) -> dict[str, object]:
        """One CPO step on ``b``; returns what it decided (case, step size, KL, costs)."""
        cfg = self.cfg
        with torch.no_grad():
            old = self.policy.dist(b.obs)
            old = Normal(old.mean.clone(), old.stddev.clone())
        adv_r = (b.adv_r - b.adv_r.mean()) / (b.adv_r.std() + 1e-8)
        adv_c = b.adv_c - b.adv_c.mean()
        if cfg.standardize_cost_adv:
            adv_c = adv_c / (b.adv_c.std() + 1e-8)

        def surrogates() -> tuple[torch.Tensor, torch.Tensor]:
            ratio = torch.exp(self.policy.dist(b.obs).log_prob(b.act).sum(-1) - b.logp)
            return (ratio * adv_r).mean(), (ratio * adv_c).mean()

        def kl() -> torch.Tensor:
            return torch.distributions.kl_divergence(old, self.policy.dist(b.obs)).sum(-1).mean()

        surr_r, surr_c = surrogates()
        g = self._grad(surr_r, retain_graph=True)
        bgrad = self._grad(surr_c)
        surr_r, surr_c = surr_r.detach(), surr_c.detach()

        def fvp(v: torch.Tensor) -> torch.Tensor:
            grad_kl = self._grad(kl(), create_graph=True)
            return self._grad(grad_kl @ v) + cfg.damping * v

        v = conjugate_gradient(fvp, g, cfg.cg_iters)
        q = float(g @ v)
        c = b.episode_cost - cfg.cost_limit  # per episode (OmniSafe's units), or
        if not cfg.episode_constraint:
            c /= max(b.episode_length, 1.0)  # per step, the units of the surrogate's mean
        delta = cfg.max_kl
        infeasible = False
        if float(bgrad @ bgrad) < 1e-16 and c < 0:  # no cost gradient, constraint inactive
            step, case = np.sqrt(2 * delta / max(q, 1e-12)) * v, "trpo"
        else:
            w = conjugate_gradient(fvp, bgrad, cfg.cg_iters)
            r, s = float(g @ w), max(float(bgrad @ w), 1e-12)
            if c > 0 and c * c / s > 2 * delta:  # no step in the trust region is feasible
                step, case, infeasible = -np.sqrt(2 * delta / s) * w, "recovery", True
            else:
                lam, nu = self._dual(q, r, s, c, delta)
                step, case = (v - nu * w) / lam, "constrained" if nu > 0 else "trpo"
        theta = self._flat()
        info = {"case": case, "infeasible": float(infeasible), "c": c}
        accepted = 0.0
        for k in range(cfg.backtrack_iters):
            frac = cfg.backtrack_coeff**k
            self._set(theta + frac * step)
            with torch.no_grad():
                new_r, new_c = surrogates()
                kl_new = float(kl())
            ok_kl = kl_new <= delta * 1.5
            ok_cost = float(new_c - surr_c) <= max(-c, 0.0) or (infeasible and new_c < surr_c)
            ok_reward = infeasible or float(new_r) >= float(surr_r) - 1e-12
            if ok_kl and ok_cost and ok_reward:
                accepted = frac
                info.update(kl=kl_new, surr_cost_change=float(new_c - surr_c))
                break
        else:
            self._set(theta)  # no acceptable step: keep the policy
        info["step"] = accepted
        # Value functions: regression on the reward and cost returns
        for _ in range(cfg.vf_iters):
            loss = ((self.v_r(b.obs).squeeze(-1) - b.ret_r) ** 2).mean() + (
                (self.v_c(b.obs).squeeze(-1) - b.ret_c) ** 2
            ).mean()
            self.vf_opt.zero_grad()
            loss.backward()
            self.vf_opt.step()
        return info

    @staticmethod
    def _dual(q: float, r: float, s: float, c: float, delta: float) -> tuple[float, float]:
        """The dual's minimiser: f(lam) = (q - 2 nu r + nu^2 s) / (2 lam) + lam delta - nu c
        with nu(lam) = max(0, (lam c + r) / s); checked at its stationary points and at the
        kink nu = 0."""

        def nu_of(lam: float) -> float:
            return max(0.0, (lam * c + r) / s)

        def f(lam: float) -> float:
            nu = nu_of(lam)
            return (q - 2 * nu * r + nu * nu * s) / (2 * lam) + lam * delta - nu * c

        cands = [np.sqrt(max(q, 1e-12) / (2 * delta))]  # nu = 0
        a_term, b_term = q - r * r / s, 2 * delta - c * c / s
        if a_term > 0 and b_term > 0:
            cands.append(np.sqrt(a_term / b_term))  # nu > 0
        if c != 0 and -r / c > 0:
            cands.append(-r / c)  # the kink
        lam = min((x for x in cands if x > 1e-12), key=f)
        return float(lam), nu_of(lam)


def subproblem_optimum(
    g: np.ndarray, b: np.ndarray, c: float, hess: np.ndarray, delta: float
) -> np.ndarray | None:
    """CPO's subproblem by a generic solver, as a reference for the dual's step: max g.x
    subject to b.x + c <= 0 and x.H.x / 2 <= delta (SLSQP from three starts, the best
    feasible end); None if no start ends feasible."""
    from scipy.optimize import minimize

    cons: list[dict[str, Any]] = [
        {"type": "ineq", "fun": lambda x: -(b @ x + c)},
        {"type": "ineq", "fun": lambda x: delta - 0.5 * x @ hess @ x},
    ]
    best = None
    for x0 in (np.zeros_like(g), -0.1 * b / np.linalg.norm(b), 0.1 * g / np.linalg.norm(g)):
        res = minimize(lambda x: -g @ x, x0, constraints=cons, method="SLSQP",
                       options={"ftol": 1e-14, "maxiter": 1000})  # fmt: skip
        if all(k["fun"](res.x) >= -1e-9 for k in cons) and (best is None or res.fun < best.fun):
            best = res
    return None if best is None else best.x


def random_subproblem(rng: np.random.Generator) -> dict[str, Any]:
    """A random instance of CPO's subproblem in 2 to 4 dimensions (g, b, c, a curvature H
    and what the step is made of: v = H^-1 g, w = H^-1 b, q, r, s), for checking a step
    against :func:`subproblem_optimum`."""
    n = int(rng.integers(2, 5))
    m = rng.normal(size=(n, n))
    hess = m @ m.T + 0.5 * np.eye(n)
    g, b, c = rng.normal(size=n), rng.normal(size=n), 0.05 * float(rng.normal())
    v, w = np.linalg.solve(hess, g), np.linalg.solve(hess, b)
    return {"g": g, "b": b, "c": c, "hess": hess, "v": v, "w": w,
            "q": float(g @ v), "r": float(g @ w), "s": float(b @ w)}  # fmt: skip


def collect(
    agent: CPO,
    reset: Callable[[], np.ndarray],
    step: Callable[[np.ndarray], tuple[np.ndarray, float, float, bool, bool]],
    episodes: int,
    generator: torch.Generator,
) -> tuple[Batch, list[dict[str, float]]]:
    """Run ``episodes`` episodes with the current policy; the batch and per-episode sums.

    ``step(action) -> (obs, reward, cost, terminated, truncated)``; a truncated episode's
    advantages bootstrap from the value functions, a terminated one's do not.
    """
    cfg = agent.cfg
    cols: dict[str, list] = {
        k: [] for k in ("obs", "act", "logp", "adv_r", "adv_c", "ret_r", "ret_c")
    }
    summary = []
    for _ in range(episodes):
        obs, done = reset(), False
        traj: list[list[Any]] = [[] for _ in range(7)]  # obs, act, logp, r, c, V_r, V_c
        o_l, a_l, lp_l, r_l, c_l, vr_l, vc_l = traj
        while not done:
            a, lp, vr, vc = agent.act(obs, generator)
            nxt, r, c, terminated, truncated = step(a)
            for col, val in (
                (o_l, obs),
                (a_l, a),
                (lp_l, lp),
                (r_l, r),
                (c_l, c),
                (vr_l, vr),
                (vc_l, vc),
            ):
                col.append(val)
            obs, done = nxt, terminated or truncated
        last_r, last_c = (0.0, 0.0) if terminated else agent.values(obs)
        adv_r, ret_r = gae(np.array(r_l), np.array(vr_l), last_r, cfg.gamma, cfg.lam)
        adv_c, ret_c = gae(np.array(c_l), np.array(vc_l), last_c, cfg.gamma, cfg.lam)
        parts: tuple[tuple[str, Any], ...] = (
            ("obs", o_l), ("act", a_l), ("logp", lp_l), ("adv_r", adv_r),
            ("adv_c", adv_c), ("ret_r", ret_r), ("ret_c", ret_c),
        )  # fmt: skip
        for key, val in parts:
            cols[key].extend(val)
        summary.append({"reward": float(sum(r_l)), "cost": float(sum(c_l)), "steps": len(r_l)})

    def t(key: str) -> torch.Tensor:
        return torch.as_tensor(np.array(cols[key]), dtype=torch.float32)

    batch = Batch(
        t("obs"), t("act"), t("logp"), t("adv_r"), t("adv_c"), t("ret_r"), t("ret_c"),
        episode_cost=float(np.mean([s["cost"] for s in summary])),
        episode_length=float(np.mean([s["steps"] for s in summary])),
    )  # fmt: skip
    return batch, summary
