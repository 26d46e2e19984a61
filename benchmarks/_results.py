"""Per-pair benchmark results as JSON lines, so an interrupted run resumes where it stopped."""
from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any


def load_results(path: str | Path, key: Callable[[dict], Any]) -> dict[Any, dict]:
    """``{key(record): record}`` from ``path`` (empty if missing; creates its folder).

    A last line cut short by an interruption is ignored: that pair simply runs again.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    done: dict[Any, dict] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue
            done[key(r)] = r
    return done
