"""Named errors of the MCAP logging layer."""

from __future__ import annotations

from pathlib import Path


class LogError(Exception):
    """An MCAP log that cannot be used: missing, not MCAP, truncated, corrupt, or of the wrong stage.

    The message always starts with the file's path, then says what is wrong with it.

    Attributes
    ----------
    path : pathlib.Path
        The offending file.
    problem : str
        What is wrong, without the path.
    """

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class LogExistsError(FileExistsError):
    """Refusing to replace an existing file (the CLI's ``--force``, ``overwrite=True`` in Python, allows it).

    Attributes
    ----------
    path : pathlib.Path
        The existing file.
    """

    def __init__(self, path: str | Path, detail: str = "") -> None:
        self.path = Path(path)
        msg = f"{self.path}: already exists; use --force to replace it (overwrite=True from Python)"
        super().__init__(msg + (f" ({detail})" if detail else ""))
