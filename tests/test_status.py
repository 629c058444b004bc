"""`python -m rl.experiments status`: where a sweep stands, from its records alone."""

import json

from rl.experiments import main
from rl.records import run_lock
from rl.status import held_locks, status

MACHINE = {"cpu": "Test CPU", "kind": "0123456789abcdef", "isa": "AVX2", "bf16_matmul": "float32"}


def write_run(out, folder, variant, seed, rewards, steps=100, machine=MACHINE, **cfg):
    path = out / "records" / folder / f"seed{seed}.jsonl"
    path.parent.mkdir(parents=True, exist_ok=True)
    config = {"variant": variant, "seed": seed, "robot_model": "one_step", **cfg}
    header = {"config": config, "commit": "abcdef0123456789", "machine": machine}
    lines = [json.dumps({"header": header})]
    for i, r in enumerate(rewards):
        rec = {"episode": i, "outcome": "failure", "reward": r, "learner_reward": r,
               "steps": steps, "total_steps": steps * (i + 1), "interventions": 0,
               "projections": 0, "infeasible_steps": 0, "min_distance": 1.0,
               "wall_time": 0.1}  # fmt: skip
        lines.append(json.dumps(rec))
    path.write_text("\n".join(lines) + "\n")
    return path


def row(text, name):
    return next(ln for ln in text.splitlines() if ln.startswith(f"| {name} |"))


def test_runs_are_counted_per_row_against_both_protocols(tmp_path):
    write_run(tmp_path, "rl", "RL", 0, [0.0] * 50)  # Table I only
    write_run(tmp_path, "rl", "RL", 1, [0.0] * 300)  # capped: Table II too
    write_run(tmp_path, "rl", "RL", 3, [0.0] * 7)  # partial
    write_run(tmp_path, "ssa-rl", "SSA+RL", 0, [2000.0] * 50)  # at the threshold by 50
    write_run(tmp_path, "ssa-rl", "SSA+RL", 1, [0.0] * 40 + [2000.0] * 20)  # reached at 60
    write_run(tmp_path, "ssa-rl", "SSA+RL", 2, [0.0] * 40 + [2000.0] * 18)  # last 20: 1800
    write_run(tmp_path, "ssa-rl-bt", "SSA+RL", 0, [0.0], machine=None,
              td3={"bootstrap_terminal": True})  # fmt: skip
    text = status(tmp_path, episodes=50, cap=300)
    assert text.startswith(f"{tmp_path}: 7 runs in 3 rows, 526 episodes and 52,600")
    assert row(text, "RL") == "| RL | 3 | 0-1, 3 | 2 | 1 | 0 | 357 | 35,700 |"
    assert row(text, "SSA+RL") == "| SSA+RL | 3 | 0-2 | 3 | 2 | 0 | 168 | 16,800 |"
    assert row(text, "SSA+RL (bootstrap-terminal)").startswith(
        "| SSA+RL (bootstrap-terminal) | 1 |"
    )
    assert "commits: abcdef0 (7 runs)" in text
    assert "machines: Test CPU (AVX2, kind 01234567) (6 runs); not recorded (1 runs)" in text


def test_a_run_whose_lock_is_held_is_being_written(tmp_path):
    path = write_run(tmp_path, "rl", "RL", 0, [0.0] * 3)
    write_run(tmp_path, "rl", "RL", 1, [0.0] * 3)
    if held_locks() is None:  # not Linux: said so, not guessed
        assert "being written (unknown)" in status(tmp_path)
        return
    assert row(status(tmp_path), "RL").endswith("| 0 | 6 | 600 |")
    with run_lock(path):
        assert row(status(tmp_path), "RL").endswith("| 1 | 6 | 600 |")
    assert row(status(tmp_path), "RL").endswith("| 0 | 6 | 600 |")  # released, file left


def test_the_command_line_and_an_empty_folder(tmp_path, capsys):
    main(["status", "--out", str(tmp_path)])
    assert capsys.readouterr().out == f"{tmp_path}: no runs under {tmp_path / 'records'} yet.\n"
    write_run(tmp_path, "rl", "RL", 0, [0.0] * 5)
    main(["status", "--out", str(tmp_path), "--episodes", "5", "--cap", "5"])
    assert "| RL | 1 | 0 | 1 | 1 |" in capsys.readouterr().out


def test_table_two_runs_of_their_own_follow_the_sweep(tmp_path):
    write_run(tmp_path, "rl", "RL", 0, [0.0] * 50)
    assert "Table II's runs" not in status(tmp_path)
    write_run(tmp_path / "table2", "rl", "RL", 0, [0.0] * 300)  # capped
    text = status(tmp_path, episodes=50, cap=300)
    own, table2 = text.split("Table II's runs:")
    assert row(own, "RL") == "| RL | 1 | 0 | 1 | 0 | 0 | 50 | 5,000 |"
    assert row(table2, "RL") == "| RL | 1 | 0 | 1 | 1 | 0 | 300 | 30,000 |"
    assert f"{tmp_path / 'table2'}: 1 runs in 1 rows" in table2
