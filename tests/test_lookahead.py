"""``python -m rl.lookahead``: per row, the episodes whose one-step filter ran out of safe
controls (a predictive run's own count, a one-step run's infeasible steps), collisions,
plans, and success paired by seed."""

import json

from rl.lookahead import main, report


def write(root, variant, seed, episodes):
    folder = root / "records" / variant.lower().replace(" ", "-").replace("+", "-")
    folder.mkdir(parents=True, exist_ok=True)
    head = {"header": {"config": {"variant": variant, "seed": seed, "robot_model": "one_step"}}}
    lines = [json.dumps(head)] + [json.dumps({"episode": i, **e}) for i, e in enumerate(episodes)]
    (folder / f"seed{seed}.jsonl").write_text("\n".join(lines) + "\n")


def episode(outcome, infeasible=0, predictive=False):
    e = {"outcome": outcome, "reward": 0.0, "learner_reward": 0.0, "steps": 100,
         "total_steps": 100, "interventions": 10, "projections": 40, "min_distance": 0.1,
         "wall_time": 1.0, "infeasible_steps": 0 if predictive else infeasible}  # fmt: skip
    if predictive:
        e.update(one_step_infeasible_steps=infeasible, plans={"kept": 60, "modified": 40})
    return e


def test_counts_and_pairs(tmp_path, capsys):
    out, base = tmp_path / "new", tmp_path / "old"
    for seed in range(6):
        write(base, "SSA+RL", seed, [episode("failure", 3), episode("success")])
        write(out, "Predictive SSA+RL", seed, [episode("success", predictive=True)] * 2)
    text = report(out, base, episodes=2)
    rows = {line.split(" | ")[0][2:]: line for line in text.splitlines() if line.startswith("| ")}
    assert "| 6 (6) | 12 | 6 (50.0%) | 0 | 50.0 |" in rows["SSA+RL"]
    assert "| 6 (6) | 12 | 0 (0.0%) | 0 | 100.0 |" in rows["Predictive SSA+RL"]
    assert "| 720 / 480 / 0 / 0 |" in rows["Predictive SSA+RL"]
    paired = rows["Predictive SSA+RL minus SSA+RL"]
    assert "| 6 | 50.0 | 100.0 | +50.0" in paired and "| 6 / 0 |" in paired
    main([str(out), "--baseline", str(base), "--episodes", "2"])
    assert "Predictive SSA+RL minus SSA+RL" in capsys.readouterr().out
