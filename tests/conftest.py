"""Shared fixtures. Environments are expensive (seconds to build): share them per module."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest


def run_cli(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run the real `t2s` command line in a fresh process."""
    return subprocess.run(
        [sys.executable, "-m", "t2s.cli.main", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "COLUMNS": "200"},
    )


@pytest.fixture(scope="session")
def cli():
    return run_cli
