"""`t2s experts ...` commands."""

from __future__ import annotations

import typer

app = typer.Typer(help="experts commands.", no_args_is_help=True)
