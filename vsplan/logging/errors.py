"""Named errors of the MCAP logging layer (defined in :mod:`vsplan.errors`, the one hierarchy)."""

from __future__ import annotations

from vsplan.errors import LogError, LogExistsError, RecordError, SchemaError

__all__ = ["LogError", "LogExistsError", "RecordError", "SchemaError"]
