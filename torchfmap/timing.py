"""Seconds per stage of a multi-stage computation (the matcher, the partial solve, the symmetry)."""
from __future__ import annotations

import time

__all__ = ["StageTimer"]


class StageTimer:
    """Each call ``timer("name")`` closes a stage: the seconds since the previous call (or since
    construction) are added to ``timings["name"]``; with ``verbose``, also printed."""

    def __init__(self, verbose: bool = False) -> None:
        self.timings: dict[str, float] = {}
        self.verbose = verbose
        self.t = time.perf_counter()

    def __call__(self, name: str) -> None:
        now = time.perf_counter()
        self.timings[name] = self.timings.get(name, 0.0) + now - self.t
        if self.verbose:
            print(f"  {name:<12s} {now - self.t:7.3f} s")
        self.t = now
