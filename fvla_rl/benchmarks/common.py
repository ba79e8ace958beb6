"""Shared helpers for the benchmark scripts: timing and the table they print."""

from __future__ import annotations

import time
from contextlib import contextmanager


@contextmanager
def timer(out: dict, name: str):
    t0 = time.perf_counter()
    yield
    out[name] = time.perf_counter() - t0


def print_table(title: str, rows: list[tuple[str, float, str]]) -> None:
    """rows: (name, value, unit); printed as a markdown table."""
    print(f"\n{title}\n")
    print("| measurement | value |\n| --- | --- |")
    for name, value, unit in rows:
        print(f"| {name} | {value:,.2f} {unit} |")
