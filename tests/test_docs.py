"""The documentation site builds without a warning, every code block of it runs as
written, and every command the README and the site give is one its command line accepts.

Python blocks run in the order of their page, sharing its names (a page is read top to
bottom); the README's run one by one in ``tests/test_readme.py``. A command is checked by
parsing it with the parser its ``main`` builds (options, choices and values), not by
running it: most train for hours. The quick ones run in ``tests/test_readme.py``.
"""

import importlib
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
from cli_helpers import COMMANDS as CLI
from cli_helpers import parser_of

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = sorted(DOCS.glob("*.md"))
SB3 = "from stable_baselines3"  # trains for a while: tests/test_readme.py runs it


def test_the_site_builds_without_a_warning(tmp_path):
    if importlib.util.find_spec("mkdocs") is None:
        pytest.skip("mkdocs is not installed (pip install -e '.[dev]')")
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env={"NO_MKDOCS_2_WARNING": "1", "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "WARNING" not in proc.stderr, proc.stderr[-3000:]
    assert (tmp_path / "api" / "index.html").stat().st_size > 100_000  # the docstrings


def _blocks(page: Path) -> list[str]:
    blocks = re.findall(r"```python\n(.*?)```", page.read_text(), flags=re.S)
    return [b for b in blocks if SB3 not in b]


@pytest.mark.parametrize("page", [p.name for p in PAGES if _blocks(p)])
def test_every_code_block_of_a_page_runs(page, capsys, monkeypatch, tmp_path):
    blocks = _blocks(DOCS / page)
    monkeypatch.chdir(tmp_path)  # whatever a block writes goes here
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, f"docs/{page}", "exec"), namespace)


def _commands():
    texts = [("README.md", (ROOT / "README.md").read_text())]
    texts += [(f"docs/{p.name}", p.read_text()) for p in PAGES]
    found = []
    for where, text in texts:
        lines = [
            line.split("  #")[0].strip()
            for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S)
            for line in block.splitlines()
        ]
        lines += [c for c in re.findall(r"(?m)^\| `(python -m [^`]+)` \|", text) if "\\|" not in c]
        for command in lines:
            for part in command.split("&&"):
                words = shlex.split(part)
                python = bool(words) and words[0].rsplit("/", 1)[-1] in ("python", "python3")
                if len(words) > 2 and python and words[1] == "-m":
                    found.append((where, words[2], words[3:]))
    return found


COMMANDS = _commands()


def test_the_commands_are_found():
    assert len(COMMANDS) > 30 and {m for _, m, _ in COMMANDS} >= {"verify", "rl.experiments"}


@pytest.mark.parametrize(
    "where, module, args", COMMANDS, ids=[f"{w}: {m} {' '.join(a)}"[:90] for w, m, a in COMMANDS]
)
def test_every_command_is_one_its_command_line_accepts(where, module, args, monkeypatch):
    if module not in CLI:
        assert module in ("pytest", "venv", "pip"), f"{where}: no parser known for {module}"
        return
    parser = parser_of(CLI[module], monkeypatch)
    if module == "rl.experiments" and args and args[0] == "reproduce":
        args = [a if not a.endswith(".jsonl") else str(ROOT / a) for a in args]
    try:
        parser.parse_args(args)
    except SystemExit as exc:  # argparse's error exit (a --help exits 0)
        assert exc.code == 0, f"{where}: python -m {module} {' '.join(args)} is refused"


QUICK = [  # the commands the README gives that take seconds, run exactly as written
    ("safefilter", []),
    ("envs", ["--seed", "2", "--out", "traj.png"]),
    ("rl.experiments", ["safety", "--quick"]),
    ("verify", ["certify", "--help"]),
]


@pytest.mark.slow
@pytest.mark.parametrize("module, args", QUICK, ids=[" ".join([m, *a]) for m, a in QUICK])
def test_the_quick_commands_run_as_written(module, args, tmp_path):
    """In a folder of their own (what they write goes there), as a newcomer types them."""
    assert ("README.md", module, args) in COMMANDS  # still the README's
    proc = subprocess.run(
        [sys.executable, "-m", module, *args],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip()
