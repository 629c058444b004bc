"""What every example's picture ends with."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def finish(fig: Any, title: str, path: str | Path | None) -> Any:
    """Title and lay out ``fig``, save it to ``path`` (if given) and return it."""
    fig.suptitle(title)
    fig.tight_layout()
    if path is not None:
        fig.savefig(Path(path), dpi=90)
    return fig
