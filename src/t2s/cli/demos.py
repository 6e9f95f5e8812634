"""`t2s demos ...` commands."""

from __future__ import annotations

import typer

app = typer.Typer(help="demos commands.", no_args_is_help=True)
