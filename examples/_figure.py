"""What every example's picture ends with, and its command line."""

from __future__ import annotations

import argparse
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any


def finish(fig: Any, title: str, path: str | Path | None) -> Any:
    """Title and lay out ``fig``, save it to ``path`` (if given) and return it."""
    fig.suptitle(title)
    fig.tight_layout()
    if path is not None:
        fig.savefig(Path(path), dpi=90)
    return fig


def main(
    name: str, doc: str, draw: Callable[..., str], flags: dict[str, str] | None = None
) -> None:
    """The example's command line: run the closed loop, draw it to ``--out`` (a file in
    the system's temporary folder by default, so a run never overwrites the figures the
    documentation shows) and say what it found and where it wrote. ``flags``: the
    example's own switches (name: help), passed to ``draw`` as keywords."""
    parser = argparse.ArgumentParser(
        prog=f"python examples/{name}.py", description=doc.strip().split("\n")[0]
    )
    default = Path(tempfile.gettempdir()) / f"{name}.png"
    parser.add_argument(
        "--out", type=Path, default=default, help=f"where to save the figure (default {default})"
    )
    for flag, text in (flags or {}).items():
        parser.add_argument(f"--{flag}", action="store_true", help=text)
    args = parser.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    options = {flag: getattr(args, flag) for flag in flags or {}}
    print(f"{draw(args.out, **options)}; figure saved to {args.out}")
