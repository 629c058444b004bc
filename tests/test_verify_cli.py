"""``python -m verify``: exit codes scripts can trust, bad values refused clearly."""

import json
import subprocess
import sys

import numpy as np
import pytest

import verify
from verify.__main__ import PROVED, REFUTED, UNKNOWN, USAGE, main


def test_exit_codes(capsys):
    assert main(["certify"]) == REFUTED  # the paper's index with its velocity bound
    fast_proof = ["--v-max", "0", "--u-max", "0.2", "--robot-speed", "0.005"]
    assert main(["certify", *fast_proof, "--obstacle-speed", "0.005"]) == PROVED
    assert main(["certify", "--v-max", "0", "--max-boxes", "10"]) == UNKNOWN
    out = capsys.readouterr().out
    assert "refuted after" in out and "proved after" in out and "unknown after" in out


@pytest.mark.parametrize(
    "args, message",
    [
        (["--d-low", "0.2", "--d-high", "0.1"], "distance range is empty"),
        (["--d-high", "nan"], "--d-high must be a finite number"),
        (["--k", "-1"], "--k must be >= 0"),
        (["--eta", "0"], "--eta must be positive"),
        (["--max-boxes", "0"], "--max-boxes must be positive"),
        (["--eta", "abc"], "invalid float value"),
        (["--obstacles", "0"], "--obstacles must be a positive integer"),
        (["--obstacles", "2", "--v-max", "0"], "--obstacles above 1 needs each obstacle"),
        (["--obstacles", "2", "--boundary", "1e-3"], "--boundary is a one-obstacle claim"),
    ],
)
def test_bad_values_are_usage_errors(args, message, capsys):
    with pytest.raises(SystemExit) as info:
        main(["certify", *args])
    assert info.value.code == USAGE
    assert message in capsys.readouterr().err


def test_relative_coordinates_are_said_so_and_split_into_user_bounds(capsys):
    assert main(["certify", "--v-max", "0", "--k", "0.05", "--json"]) == REFUTED
    out = json.loads(capsys.readouterr().out)
    assert out["verdict"] == "refuted" and out["exit_code"] == REFUTED
    ex = out["counterexample"]
    robot, obstacle = np.array(ex["robot"]), np.array(ex["obstacle"])
    assert np.all(np.abs(robot[2:]) <= 0.02) and np.all(np.abs(obstacle[2:]) <= 0.02)
    np.testing.assert_allclose(robot[2:] - obstacle[2:], ex["relative_velocity"])
    assert ex["margin"] > 0
    assert main(["certify", "--v-max", "0", "--k", "0.05"]) == REFUTED
    assert "relative coordinates" in capsys.readouterr().out


def test_json_and_resume_continue_an_unknown(tmp_path, capsys):
    assert main(["certify", "--v-max", "0", "--max-boxes", "5000", "--json"]) == UNKNOWN
    first = json.loads(capsys.readouterr().out)
    saved = tmp_path / "open.json"
    saved.write_text(json.dumps(first))
    assert first["undecided"] and 0 < first["decided_fraction"] < 1
    code = main(
        ["certify", "--v-max", "0", "--max-boxes", "5000", "--resume", str(saved), "--json"]
    )
    second = json.loads(capsys.readouterr().out)
    assert code == UNKNOWN and second["decided_fraction"] > first["decided_fraction"]
    with pytest.raises(SystemExit) as info:
        main(["certify", "--resume", str(tmp_path / "missing.json")])
    assert info.value.code == USAGE


def test_each_subcommand_shows_its_own_options():
    def helptext(command):
        return subprocess.run(
            [sys.executable, "-m", "verify", command, "--help"], capture_output=True, text=True
        ).stdout

    certify_help, falsify_help = helptext("certify"), helptext("falsify")
    assert "--json" in certify_help and "--resume" in certify_help and "--seed" not in certify_help
    assert "--seed" in falsify_help and "--max-boxes" not in falsify_help
    top = subprocess.run([sys.executable, "-m", "verify", "--help"], capture_output=True, text=True)
    assert "``" not in top.stdout + certify_help + falsify_help  # no RST markup


def test_public_functions():
    assert callable(verify.certify) and callable(verify.falsify)


def test_boundary_claims_on_the_paper_index(capsys):
    """On the band 0 <= phi <= 1e-3: the strict claim (eta 0.5) is refuted with the paper's
    velocity bound and obstacles as fast as the robot; phi_dot <= 0 is proved without the
    velocity bound. (With the paper's obstacle speeds both are proved: test_certify_paper.)"""
    assert main(["certify", "--boundary", "1e-3", "--obstacle-speed", "0.02"]) == REFUTED
    assert main(["certify", "--boundary", "1e-3", "--eta", "0", "--v-max", "0"]) == PROVED
    with pytest.raises(SystemExit) as info:
        main(["certify", "--boundary", "-1"])
    assert info.value.code == USAGE
    with pytest.raises(SystemExit):
        main(["certify", "--eta", "0"])  # eta 0 only for the boundary claim
    assert "--eta must be positive" in capsys.readouterr().err


def test_synthesize_command(capsys):
    args = ["synthesize", "--v-max", "0", "--robot-speed", "0.005", "--obstacle-speed", "0.005"]
    assert main([*args, "--k-values", "0.02", "0.1", "1", "--margins", "0"]) == PROVED
    out = capsys.readouterr().out
    assert "k=0.02, margin=0: falsified" in out and "proved: k=1" in out
    assert main([*args, "--k-values", "0.02", "--margins", "0", "--rounds", "0"]) == REFUTED


def test_the_robot_model_defaults_to_the_experiments_one_step_model(capsys):
    assert main(["certify"]) == REFUTED
    out = capsys.readouterr().out
    assert "one_step model" in out
    assert main(["certify", "--robot-model", "continuous"]) == REFUTED
    out = capsys.readouterr().out
    assert "continuous model" in out


@pytest.mark.parametrize(
    "args",
    [[], ["--v-max", "0"], ["--k", "0.05"], ["--boundary", "1e-3", "--eta", "0", "--v-max", "0"]],
)
def test_the_symmetry_reduction_gives_the_verdict_of_the_whole_region(args, capsys):
    """The eighth 0 <= o_y <= o_x decides what the whole region decides."""
    reduced = main(["certify", *args])
    whole = main(["certify", "--no-symmetry", *args])
    assert reduced == whole != UNKNOWN
    out = capsys.readouterr().out
    boxes = [int(line.split(" after ")[1].split()[0].replace(",", "")) for line in
             out.splitlines() if " after " in line]  # fmt: skip
    assert boxes[0] <= boxes[1]  # and it searches less


def test_everywhere_is_a_claim_of_its_own(capsys):
    """--everywhere (a CBF's claim: every state in range) is proved where SSA's is, has a
    digest of its own (so neither resumes the other), and excludes --boundary."""
    fast_proof = ["--v-max", "0", "--u-max", "0.2", "--robot-speed", "0.005",
                  "--obstacle-speed", "0.005", "--json"]  # fmt: skip
    assert main(["certify", *fast_proof, "--everywhere"]) == PROVED
    cbf = json.loads(capsys.readouterr().out)
    assert main(["certify", *fast_proof]) == PROVED
    ssa = json.loads(capsys.readouterr().out)
    assert cbf["claim"]["everywhere"] is True and ssa["claim"]["everywhere"] is False
    assert cbf["claim_digest"] != ssa["claim_digest"]
    with pytest.raises(SystemExit) as info:
        main(["certify", "--everywhere", "--boundary", "1e-3"])
    assert info.value.code == USAGE
    capsys.readouterr()
    assert main(["falsify", "--everywhere"]) == REFUTED  # the paper's k = 1, as a CBF
    assert "every state (a CBF's claim)" in capsys.readouterr().out


def test_two_obstacles_at_once_can_leave_no_control(capsys):
    """The paper's index (k = 4) is proved with one obstacle in range at a time; two closing
    from opposite sides can leave the one-step robot no control that meets both rows."""
    assert main(["certify", "--k", "4", "--obstacles", "2", "--json"]) == REFUTED
    out = json.loads(capsys.readouterr().out)
    assert out["claim"]["obstacles"] == 2 and out["claim"]["symmetry"] is False
    robot, obstacles = np.array(out["counterexample"]["robot"]), out["counterexample"]["obstacle"]
    assert len(obstacles) == 2 and out["counterexample"]["margin"] > 0
    from safefilter import SSA

    _, _, index, *_ = verify.__main__.build_claim(
        verify.__main__._parser().parse_args(["certify", "--k", "4"])
    )
    assert SSA(index, 0.5)(robot, np.array(obstacles), np.zeros(2)).status == "infeasible"
    for o in obstacles:  # each obstacle in range, on its own side of the robot
        assert 0.03 <= np.hypot(o[0] - robot[0], o[1] - robot[1]) <= 0.18


def test_a_two_obstacle_claim_resumes_and_only_its_own(tmp_path, capsys):
    two = ["certify", "--k", "4", "--obstacles", "2", "--json"]
    assert main([*two, "--max-boxes", "300"]) == UNKNOWN
    saved = tmp_path / "two.json"
    saved.write_text(capsys.readouterr().out)
    assert main([*two, "--resume", str(saved)]) == REFUTED
    assert json.loads(capsys.readouterr().out)["counterexample"]["margin"] > 0
    with pytest.raises(SystemExit) as info:  # the one-obstacle claim is another claim
        main(["certify", "--k", "4", "--no-symmetry", "--resume", str(saved)])
    assert info.value.code == USAGE and "another claim" in capsys.readouterr().err


FLOAT_OPTIONS = ["--d-min", "--k", "--eta", "--u-max", "--v-max", "--robot-speed",
                 "--obstacle-speed", "--d-low", "--d-high", "--boundary"]  # fmt: skip


def _strict(text: str):
    def refuse(constant):
        raise ValueError(f"not JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


@pytest.mark.parametrize("value", ["5e-324", "1e100", "1e101", "0"])
@pytest.mark.parametrize("option", FLOAT_OPTIONS)
def test_every_option_value_gets_a_documented_exit_and_json(option, value, capsys, monkeypatch):
    """0, 1 or 2 with strict JSON whose exit_code is the exit, or 64 with a message:
    never 70 (an internal error) for a value the parser accepts. NumPy evaluates the
    boxes here (a C program per claim would cost seconds each)."""
    from safefilter.errors import CompilerNotFoundError
    from verify import interval_c

    def no_compiler(*args, **kwargs):
        raise CompilerNotFoundError("the test evaluates in NumPy")

    monkeypatch.setattr(interval_c.CompiledIntervalFunction, "__init__", no_compiler)
    for extra in ([], ["--robot-model", "continuous"]):
        try:
            code = main(["certify", option, value, *extra, "--max-boxes", "300", "--json"])
        except SystemExit as exc:
            code = exc.code
        captured = capsys.readouterr()
        assert code in (PROVED, REFUTED, UNKNOWN, USAGE), (option, value, extra, captured.err)
        if code == USAGE:
            assert "error:" in captured.err
        else:
            assert _strict(captured.out)["exit_code"] == code


def test_an_index_without_the_control_in_phi_dot_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as info:
        main(["certify", "--k", "0", "--robot-model", "continuous"])
    assert info.value.code == USAGE
    assert "give --k > 0" in capsys.readouterr().err
