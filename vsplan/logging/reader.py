"""Read vsplan MCAP logs back: messages per topic, metadata, and flat pandas tables.

Every problem with a file is raised as :class:`~vsplan.errors.LogError`, whose message
starts with the file's path: missing file, not an MCAP file, truncated or unfinished (no footer:
typically the ``.partial`` of a killed process), corrupt (CRC or decoding errors), wrong stage.
Damaged files can be inspected with :func:`vsplan.logging.doctor.doctor` and salvaged with
:func:`vsplan.logging.doctor.recover`.

Table layout of :func:`topic_frame`: one row per message in file order, a first column ``t``
(log time in seconds of simulated time), then the message's fields flattened:

* nested objects are joined with ``.`` (``timestamp.sec``, ``translation.x``);
* arrays of scalars or of equal-shaped arrays whose shape is the same in every message of the
  topic and that hold at most ``max_expand`` values are expanded into one column per element,
  ``name[i]`` (``name[i][j]`` for nested arrays), e.g. ``K[0]`` .. ``K[8]``, ``q[0]`` .. ``q[5]``
  (multi-dimensional ``vsplan.*`` record fields are stored flattened, so a 3x3 ``M`` gives
  ``M[0]`` .. ``M[8]`` in row-major order; :meth:`McapLog.array` restores shapes);
* other arrays (variable length, arrays of objects, large arrays) stay in one column of Python
  lists (dtype object);
* JSON ``null`` (NaN in the writer) becomes NaN; fields missing in some messages are NaN there;
* Foxglove-typed (protobuf) messages are decoded with the schema stored in the file
  (:func:`vsplan.logging.foxglove.decode`): times are ``{"sec", "nsec"}``, bytes stay ``bytes``;
* a message field literally named ``t`` is renamed ``msg.t``.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from vsplan.errors import LogError
from vsplan.logging import foxglove as fox
from vsplan.logging._records import MAGIC
from vsplan.logging.schemas import field_specs_of_schema
from vsplan.logging.writer import ABORT_METADATA, RUN_METADATA

if TYPE_CHECKING:
    import pandas as pd

_CORRUPTION = (
    McapError,
    ValueError,  # includes mcap's CRCValidationError, json.JSONDecodeError, UnicodeDecodeError
    struct.error,
    EOFError,
    KeyError,
    IndexError,
    zstandard.ZstdError,
    MemoryError,
    OverflowError,
)


@dataclass
class McapLog:
    """Content of a log read by :func:`read_mcap`.

    Attributes
    ----------
    path : Path
    profile, library : str
        From the MCAP header.
    metadata : dict of str to dict of str to str
        Metadata records by name (a later record of the same name replaces an earlier one).
    topics : dict of str to list of (float, dict)
        Topic -> ``(t, message)`` in file order, ``t`` the log time in seconds of simulated time.
    schemas : dict of str to str
        Topic -> schema name.
    encodings : dict of str to tuple of (str, str)
        Topic -> ``(schema encoding, message encoding)``.
    schema_defs : dict of str to dict
        Topic -> the JSON schema stored in the file (empty dict if none).
    """

    path: Path
    profile: str = ""
    library: str = ""
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    topics: dict[str, list[tuple[float, dict[str, Any]]]] = field(default_factory=dict)
    schemas: dict[str, str] = field(default_factory=dict)
    encodings: dict[str, tuple[str, str]] = field(default_factory=dict)
    schema_defs: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def stage(self) -> str | None:
        """Stage name from the ``vsplan.run`` metadata, or None."""
        return self.metadata.get(RUN_METADATA, {}).get("stage")

    @property
    def aborted(self) -> str | None:
        """The exception recorded when the writing ``with`` block raised, or None."""
        rec = self.metadata.get(ABORT_METADATA)
        return None if rec is None else rec.get("exception", "")

    def messages(self, topic: str) -> list[tuple[float, dict[str, Any]]]:
        """``(t, message)`` pairs of ``topic``.

        Raises
        ------
        LogError
            If the log has no such topic (the message lists the topics it has).
        """
        try:
            return self.topics[topic]
        except KeyError:
            raise LogError(
                self.path, f"no topic {topic!r}; topics: {', '.join(sorted(self.topics)) or 'none'}"
            ) from None

    def arrays(self, topic: str, name: str) -> list[np.ndarray]:
        """Field ``name`` of every message of ``topic`` as numpy arrays, shaped by its record spec.

        Multi-dimensional record fields (stored flattened) get their shape back from the
        ``x-vsplan-spec`` keyword of the schema in the file; ``null`` becomes NaN. Fields without
        a spec are converted with ``numpy.asarray``.

        Raises
        ------
        LogError
            Unknown topic, or a message without the field.
        """
        msgs = self.messages(topic)
        spec = field_specs_of_schema(self.schema_defs.get(topic, {})).get(name)
        out = []
        for t, msg in msgs:
            if name not in msg:
                raise LogError(self.path, f"topic {topic!r}: message at t={t:.9f} s has no field {name!r}")
            value = msg[name]
            if spec is not None and spec.base == "number":
                arr = np.asarray(_none_to_nan(value), dtype=float)
            else:
                arr = np.asarray(value)
            if spec is not None and len(spec.shape) > 1:
                arr = arr.reshape((-1, *spec.shape[1:]))
            out.append(arr)
        return out

    def array(self, topic: str, name: str) -> np.ndarray:
        """Field ``name`` of all messages of ``topic`` stacked: shape ``(n_messages, *field_shape)``.

        Raises
        ------
        LogError
            Unknown topic or field, or shapes that differ between messages (use :meth:`arrays`).
        """
        parts = self.arrays(topic, name)
        shapes = {a.shape for a in parts}
        if len(shapes) > 1:
            raise LogError(
                self.path, f"topic {topic!r}: field {name!r} has varying shapes {sorted(shapes)}; use arrays()"
            )
        if not parts:
            return np.zeros((0,))
        return np.stack(parts)


def _none_to_nan(value: Any) -> Any:
    if value is None:
        return float("nan")
    if isinstance(value, list):
        return [_none_to_nan(v) for v in value]
    return value


def _check_file(path: str | Path) -> Path:
    """Existence, MCAP magic at both ends; returns the path."""
    p = Path(path)
    if not p.exists():
        raise LogError(p, "file does not exist")
    if not p.is_file():
        raise LogError(p, "not a regular file")
    size = p.stat().st_size
    with open(p, "rb") as fh:
        head = fh.read(len(MAGIC))
        if head != MAGIC:
            what = "empty file" if size == 0 else "does not start with the MCAP magic"
            raise LogError(p, f"not an MCAP file ({what})")
        if size < 2 * len(MAGIC):
            raise LogError(p, f"truncated MCAP file: only {size} bytes")
        fh.seek(size - len(MAGIC))
        tail = fh.read(len(MAGIC))
    if tail != MAGIC:
        hint = " (the .partial of an interrupted run?)" if p.name.endswith(".partial") else ""
        raise LogError(
            p,
            f"truncated or unfinished MCAP file{hint}: it does not end with the closing magic; "
            f"`vsplan doctor {p}` locates the damage, `vsplan recover` salvages the complete chunks",
        )
    return p


def read_mcap(path: str | Path, topics: Iterable[str] | None = None) -> McapLog:
    """Read a whole log, checking chunk and data-section CRCs along the way.

    Parameters
    ----------
    path : str or Path
    topics : iterable of str, optional
        Decode only these topics (all by default). Metadata is always read.

    Returns
    -------
    McapLog

    Raises
    ------
    LogError
        Missing, not MCAP, truncated, or corrupt file.
    """
    p = _check_file(path)
    wanted = None if topics is None else set(topics)
    log = McapLog(path=p)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    offset_hint = ""
    try:
        with open(p, "rb") as fh:
            for rec in StreamReader(fh, validate_crcs=True).records:
                if isinstance(rec, Header):
                    log.profile, log.library = rec.profile, rec.library
                elif isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Metadata):
                    log.metadata[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None:
                        raise LogError(p, f"corrupt MCAP file: message on unknown channel {rec.channel_id}")
                    if wanted is not None and ch.topic not in wanted:
                        continue
                    if ch.topic not in log.topics:
                        sc = schemas.get(ch.schema_id)
                        log.topics[ch.topic] = []
                        log.schemas[ch.topic] = sc.name if sc else ""
                        log.encodings[ch.topic] = (sc.encoding if sc else "", ch.message_encoding)
                        log.schema_defs[ch.topic] = _schema_json(sc)
                    offset_hint = f" (topic {ch.topic!r}, log time {rec.log_time} ns)"
                    log.topics[ch.topic].append((rec.log_time * 1e-9, _decode(p, ch, schemas.get(ch.schema_id), rec)))
                    offset_hint = ""
    except LogError:
        raise
    except _CORRUPTION as exc:
        raise LogError(
            p, f"corrupt MCAP file{offset_hint}: {type(exc).__name__}: {exc}; run `vsplan doctor {p}`"
        ) from exc
    return log


def _decode(path: Path, ch: Channel, schema: Schema | None, rec: Message) -> dict[str, Any]:
    """One message as Python: JSON records parsed, Foxglove protobuf messages decoded with the file's schema."""
    if ch.message_encoding == "json":
        return json.loads(rec.data)
    if ch.message_encoding == "protobuf" and schema is not None and schema.encoding == "protobuf":
        return fox.decode(schema.name, schema.data, rec.data)
    raise LogError(
        path,
        f"topic {ch.topic!r}: cannot decode message encoding {ch.message_encoding!r} with schema encoding "
        f"{schema.encoding if schema else 'none'!r} (vsplan reads json and protobuf)",
    )


def _schema_json(schema: Schema | None) -> dict[str, Any]:
    if schema is None or schema.encoding != "jsonschema":
        return {}
    try:
        out = json.loads(schema.data)
    except ValueError:
        return {}
    return out if isinstance(out, dict) else {}


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """Only the metadata records of a log (fast: uses the summary's metadata index).

    Raises
    ------
    LogError
        Missing, not MCAP, truncated, or corrupt file.
    """
    p = _check_file(path)
    out: dict[str, dict[str, str]] = {}
    try:
        with open(p, "rb") as fh:
            for rec in make_reader(fh).iter_metadata():
                out[rec.name] = dict(rec.metadata)
    except _CORRUPTION as exc:
        raise LogError(p, f"corrupt MCAP file: {type(exc).__name__}: {exc}") from exc
    return out


def stage_of(path: str | Path) -> str:
    """The stage that wrote the log (``vsplan.run`` metadata ``stage``).

    Raises
    ------
    LogError
        Unreadable file, or no ``vsplan.run`` metadata with a stage.
    """
    meta = read_metadata(path)
    stage = meta.get(RUN_METADATA, {}).get("stage")
    if not stage:
        raise LogError(path, f"no {RUN_METADATA!r} metadata with a stage: not written by a vsplan stage")
    return stage


def require_stage(path: str | Path, stage: str) -> str:
    """Check that ``path`` is a finished log of ``stage``; returns the stage.

    Raises
    ------
    LogError
        Unreadable file, or a log of another stage (the message names both).
    """
    found = stage_of(path)
    if found != stage:
        raise LogError(path, f"wrong stage: this is a {found!r} log, expected a {stage!r} log")
    return found


# --------------------------------------------------------------------------------------------------
# tables


def _flatten(prefix: str, value: Any, out: dict[str, Any]) -> None:
    if isinstance(value, dict) and value:
        for k, v in value.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    else:
        out[prefix] = value


def _shape(value: Any) -> tuple[int, ...] | None:
    """Shape of a rectangular nested list of scalars, None otherwise."""
    if not isinstance(value, list):
        return ()
    if not value:
        return (0,)
    inner = [_shape(v) for v in value]
    first = inner[0]
    if first is None or any(s != first for s in inner):
        return None
    if first == () and any(isinstance(v, dict) for v in value):
        return None
    return (len(value), *first)


def _expand(name: str, value: Any, out: dict[str, Any]) -> None:
    if isinstance(value, list):
        for i, v in enumerate(value):
            _expand(f"{name}[{i}]", v, out)
    else:
        out[name] = value


def flatten_messages(messages: list[tuple[float, dict[str, Any]]], max_expand: int = 64) -> pd.DataFrame:
    """Flatten ``(t, message)`` pairs into a DataFrame (layout described in the module docstring)."""
    import pandas as pd  # lazy: writing logs does not need pandas

    rows: list[dict[str, Any]] = []
    for _, msg in messages:
        flat: dict[str, Any] = {}
        _flatten("", msg, flat)
        if "t" in flat:
            flat = {("msg.t" if k == "t" else k): v for k, v in flat.items()}
        rows.append(flat)
    columns: list[str] = []
    seen: set[str] = set()
    for row in rows:
        for k in row:
            if k not in seen:
                seen.add(k)
                columns.append(k)
    expand: set[str] = set()
    for col in columns:
        values = [row.get(col) for row in rows]
        if not all(isinstance(v, list) for v in values):
            continue
        shapes = {_shape(v) for v in values}
        if len(shapes) == 1:
            (shape,) = shapes
            if shape is not None and 0 < _prod(shape) <= max_expand:
                expand.add(col)
    data: dict[str, list[Any]] = {"t": [t for t, _ in messages]}
    order: list[str] = ["t"]
    for col in columns:
        if col in expand:
            sub: dict[str, list[Any]] = {}
            for i, row in enumerate(rows):
                cells: dict[str, Any] = {}
                _expand(col, row[col], cells)
                for k, v in cells.items():
                    sub.setdefault(k, [None] * len(rows))[i] = v
            for k, v in sub.items():
                data[k] = v
                order.append(k)
        else:
            data[col] = [row.get(col) for row in rows]
            order.append(col)
    frame = pd.DataFrame({k: pd.Series(data[k], dtype=_dtype(data[k])) for k in order}, columns=order)
    return frame


def _prod(shape: tuple[int, ...]) -> int:
    n = 1
    for d in shape:
        n *= d
    return n


def _dtype(values: list[Any]) -> str | None:
    """float64 for numeric columns with nulls (so None becomes NaN), object for lists, else infer."""
    if any(isinstance(v, list | dict) for v in values):
        return "object"
    present = [v for v in values if v is not None]
    if not present:
        return "float64"  # all null: JSON null only comes from NaN numbers
    if present and all(isinstance(v, int | float) and not isinstance(v, bool) for v in present):
        if len(present) != len(values) or any(isinstance(v, float) for v in present):
            return "float64"
        return "int64"
    return None


def topic_frame(path: str | Path | McapLog, topic: str, max_expand: int = 64) -> pd.DataFrame:
    """One topic of a log as a flat DataFrame (layout in the module docstring).

    Parameters
    ----------
    path : str, Path or McapLog
        A log file, or an already read :class:`McapLog`.
    topic : str
    max_expand : int, optional
        Largest fixed-shape array (number of values) expanded into ``name[i]`` columns.

    Returns
    -------
    pandas.DataFrame
        Column ``t`` (s) first, one row per message.

    Raises
    ------
    LogError
        Unreadable file or unknown topic.
    """
    log = path if isinstance(path, McapLog) else read_mcap(path, topics=[topic])
    if topic not in log.topics and not isinstance(path, McapLog):
        log = read_mcap(log.path)  # to list the topics the file does have
    return flatten_messages(log.messages(topic), max_expand=max_expand)
