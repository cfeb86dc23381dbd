"""Tables for the terminal: what a command prints, built next to the report it shows."""

from __future__ import annotations

from collections.abc import Iterable, Sequence


def text_table(title: str, columns: Sequence[str], rows: Iterable[Sequence[str]], justify: str | None = None,
               no_wrap_first: bool = False):
    """A rich Table of string cells; `justify` for every column but the first (e.g. "right")."""
    from rich.table import Table

    table = Table(title=title)
    for i, c in enumerate(columns):
        table.add_column(c, justify=(justify if i and justify else "left"), no_wrap=no_wrap_first and i == 0)
    for row in rows:
        table.add_row(*row)
    return table
