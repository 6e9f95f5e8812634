"""The one console every command prints to, and tables that reach a log whole.

rich lays out for 80 columns when stdout is not a terminal, so a table piped to a file or
read from a background job's log had its cells cut ("runni…"). A title longer than the
table still wraps to the table's width.
"""

from __future__ import annotations

from rich.console import Console
from rich.table import Table

console = Console()


def print_table(table: Table) -> None:
    """``table`` as wide as the terminal allows, or, piped or logged, as wide as it needs."""
    if not console.is_terminal:
        needed = console.measure(table, options=console.options.update_width(10_000)).maximum
        console.width = max(console.width, needed)
    console.print(table)
