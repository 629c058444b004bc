"""The README is executable: its snippet runs, its table is what the code prints, and
.ci/run calls the test command it gives."""

import re
from pathlib import Path

import numpy as np
import pytest

from safefilter import (
    CBF,
    SSA,
    AdaptedSSA,
    ControlAffineSystem,
    LinearCBF,
    ObstacleModel,
    ProbabilisticShield,
    SafetyIndex,
)

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


SB3 = "from stable_baselines3"  # the block that needs the optional extra runs on its own
DOCS = ROOT / "docs"


def python_blocks(text: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_readme_snippets_each_run_alone_and_print_what_they_say(capsys):
    """Each README snippet runs as written in a fresh namespace (a newcomer pastes one),
    and every ``print(...)  # text`` line prints that text."""
    blocks = python_blocks(README)
    assert len(blocks) >= 4, "README lost a python snippet"
    for block in blocks:
        exec(compile(block, "README.md", "exec"), {})
        said = [
            ln.split("  # ", 1)[1]
            for ln in block.splitlines()
            if ln.startswith("print(") and "  # " in ln
        ]
        printed = capsys.readouterr().out.splitlines()
        assert printed[: len(said)] == said or said == [], (block[:60], printed, said)
        assert len(printed) == len([ln for ln in block.splitlines() if ln.startswith("print(")])


@pytest.mark.slow
def test_stable_baselines3_example_learns_behind_the_filter(capsys):
    (block,) = [b for b in python_blocks((DOCS / "environment.md").read_text()) if SB3 in b]
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        pytest.skip("stable-baselines3 is not installed (pip install -e '.[sb3]')")
    namespace: dict = {}
    exec(compile(block, "docs/environment.md", "exec"), namespace)
    log, model = namespace["log"], namespace["model"]
    assert model.num_timesteps == 3000 and log.episodes >= 1
    assert log.interventions > 0  # the filter acted while TD3 learned
    assert "the filter intervened" in capsys.readouterr().out


def test_ci_runs_the_readme_test_command():
    section = README.split("## Two commands", 1)[1].split("\n## ", 1)[0]
    commands = re.findall(r"```bash\n(.*?)\n```", section, flags=re.S)
    assert len(commands) == 2
    assert commands[1] in (ROOT / ".ci" / "run").read_text()


def test_filter_table_matches_the_code():
    system = ControlAffineSystem.double_integrator()
    obstacle = ObstacleModel.constant_velocity()
    index = SafetyIndex.distance(system, obstacle, d_min=0.12, k=1.0)
    filters = {
        "SSA": SSA(index, eta=0.5),
        "AdaptedSSA": AdaptedSSA(index, eta=0.5, horizon=3),
        "CBF": CBF(index, gamma=0.5),
        "LinearCBF": LinearCBF(system, obstacle, d_min=0.12, k=1, gamma=0.5),
        "ProbabilisticShield": ProbabilisticShield(index),
    }
    x, obs, u_ref = np.array([0, 0, 0, 0.01]), np.array([[0.04, 0.1, -0.01, 0.0]]), [0, 0.005]
    page = (DOCS / "filters.md").read_text()
    rows = re.findall(r"^\| `(\w+)\(.*?\| \((-?[\d.]+), (-?[\d.]+)\) \| (\w+)", page, flags=re.M)
    assert {r[0] for r in rows} == set(filters)
    for name, u0, u1, status in rows:
        r = filters[name](x, obs, u_ref)
        print(name, np.round(r.u, 4), r.status)
        assert r.status == status
        np.testing.assert_allclose(r.u, [float(u0), float(u1)], atol=5e-5)


@pytest.mark.parametrize("seed", [0])
def test_demo_runs(capsys, seed):
    from safefilter.__main__ import run

    run(seed=seed, steps=20)
    out = capsys.readouterr().out
    for name in ("SSA", "AdaptedSSA", "CBF", "LinearCBF", "Shield"):
        assert name in out


QUICK_CLAIM = 500_000
"""Box counts up to which the verify page's lines are run here (a few seconds each)."""
VERIFY_PAGE = (ROOT / "docs" / "verify.md").read_text()


def _verify_lines():
    """(arguments, verdict, boxes) of each ``python -m verify certify`` line the verify
    page gives a box count for: the line after it (``# refuted after N boxes``) or its comment
    (``# proved, N boxes``)."""
    after = re.findall(
        r"^python -m verify (certify[^#\n]*?)\s+#[^\n]*\n# (proved|refuted|unknown) after "
        r"([\d,]+) boxes",
        VERIFY_PAGE,
        flags=re.M,
    )
    inline = re.findall(
        r"^python -m verify (certify[^#\n]*?)\s+# (proved|refuted)[^,\n]*, ([\d,]+) boxes",
        VERIFY_PAGE,
        flags=re.M,
    )
    return [(a.split(), v, int(n.replace(",", ""))) for a, v, n in after + inline]


def test_the_verify_pages_numbers_come_from_the_commands(capsys):
    from verify.__main__ import main

    lines = _verify_lines()
    assert len(lines) >= 10, "docs/verify.md lost its verify lines"
    quick = [line for line in lines if line[2] <= QUICK_CLAIM]
    assert len(quick) >= 4
    for args, verdict, boxes in quick:
        main(args)
        out = capsys.readouterr().out
        assert f"{verdict} after {boxes:,} boxes" in out, (args, out)
