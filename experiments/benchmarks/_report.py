"""``--json`` for the benchmark scripts: the table goes to stderr, one JSON object of named figures to stdout."""

from __future__ import annotations

import contextlib
import json
import sys
from collections.abc import Iterator
from typing import Any


@contextlib.contextmanager
def report(as_json: bool) -> Iterator[dict[str, Any]]:
    """Collect the named figures of a benchmark; with ``as_json`` print them as one JSON object on stdout
    (the human-readable table is sent to stderr instead)."""
    figures: dict[str, Any] = {}
    if not as_json:
        yield figures
        return
    stdout = sys.stdout
    with contextlib.redirect_stdout(sys.stderr):
        yield figures
    stdout.write(json.dumps(figures, sort_keys=True) + "\n")
