"""Shared helper for the benchmark scripts: the table they print."""

from __future__ import annotations


def print_table(title: str, rows: list[tuple[str, float, str]]) -> None:
    """rows: (name, value, unit); printed as a markdown table."""
    print(f"\n{title}\n")
    print("| measurement | value |\n| --- | --- |")
    for name, value, unit in rows:
        print(f"| {name} | {value:,.2f} {unit} |")
