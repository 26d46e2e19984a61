"""What the benchmarks share: per-pair results as JSON lines (an interrupted run resumes where it
stopped), the data folder, and the timing of a call."""
from __future__ import annotations

import json
import statistics
import sys
import time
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


#: The FAUST_r folder beside the checkout (``../shared/data/FAUST_r``), the benchmarks' default ``--data``.
FAUST_R = Path(__file__).resolve().parents[2] / "shared" / "data" / "FAUST_r"


def existing_data(path: str | Path) -> Path | None:
    """``path`` as a :class:`~pathlib.Path`, or ``None`` after saying on stderr that it is missing
    (the benchmark then exits with status 2)."""
    data = Path(path)
    if not data.exists():
        print(f"no FAUST_r at {data}", file=sys.stderr)
        return None
    return data


def median_time(fn: Callable[[], Any], runs: int) -> float:
    """Median seconds of ``runs`` calls of ``fn`` after one warm-up call."""
    fn()
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)
