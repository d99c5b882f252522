"""Small helpers shared by the commands: JSON output, progress on stderr."""
from __future__ import annotations

import json
import sys
from typing import Any

import click


def emit_json(obj: Any) -> None:
    """Print exactly one JSON document on stdout (the contract's ``--json``)."""
    sys.stdout.write(json.dumps(obj, indent=2, allow_nan=False) + "\n")
    sys.stdout.flush()


def info(msg: str) -> None:
    """Progress and human messages go to stderr so that ``--json`` stdout stays clean."""
    click.echo(msg, err=True)
