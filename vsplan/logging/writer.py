"""Crash-safe MCAP writer for vsplan's pipeline stages.

:class:`McapLogWriter` writes to ``<path>.partial`` and renames it to ``<path>`` only when the
``with`` block ends cleanly, so a file that has its final name is always a finished log. Messages
are grouped in zstd-compressed chunks; the open chunk is closed and the OS file flushed whenever it
spans more than ``flush_interval_s`` of *simulated* time or grows past ``chunk_size`` bytes, so a
process killed with SIGKILL loses at most the open chunk (recover the rest with
:func:`vsplan.logging.doctor.recover`).

How the chunk boundary is forced: ``mcap.writer.Writer.flush()`` (public in the installed mcap
1.6) finalizes the chunk in progress (compresses it, writes the Chunk record and its MessageIndex
records), writes everything buffered and flushes the stream; it writes nothing when the chunk holds
no message. With an mcap release that lacks ``flush()`` the same private steps are called
(``Writer._Writer__finalize_chunk`` then ``Writer._Writer__flush``), and :class:`McapLogWriter`
refuses to start if neither exists. Chunks that mcap closes by itself because of ``chunk_size`` are
detected by the stream position moving during ``add_message``; the OS file is flushed then too.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType, Writer

from vsplan.errors import LogExistsError, SchemaError
from vsplan.logging import foxglove as fox
from vsplan.logging.live import LiveServer, active_live_server
from vsplan.logging.schemas import (
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    encode_message,
    get_schema,
    is_record_schema,
    normalize_record,
    schema_bytes,
    time_msg,
    time_ns,
    to_jsonable,
)

RUN_METADATA = "vsplan.run"
"""Name of the metadata record describing the run (stage, config, seed, version, git commit)."""

ABORT_METADATA = "vsplan.aborted"
"""Name of the metadata record written when the ``with`` block raised."""

PARTIAL_SUFFIX = ".partial"

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


def partial_path(path: str | Path) -> Path:
    """The temporary name ``<path>.partial`` a log has while it is written."""
    p = Path(path)
    return p.with_name(p.name + PARTIAL_SUFFIX)


def vsplan_version() -> str:
    """The installed vsplan version (``"unknown"`` if it cannot be determined)."""
    try:
        from vsplan import __version__

        return str(__version__)
    except ImportError:  # pragma: no cover - vsplan is always importable here
        return "unknown"


def _git(args: list[str], cwd: Path) -> str | None:
    env = dict(os.environ, GIT_OPTIONAL_LOCKS="0", LC_ALL="C")
    try:
        res = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=10, check=False, env=env)
    except (OSError, subprocess.SubprocessError):
        return None
    if res.returncode != 0:
        return None
    return res.stdout.strip()


def git_commit(cwd: str | Path | None = None) -> tuple[str, str]:
    """The git commit of the vsplan source tree and whether the tree has uncommitted changes.

    Never raises: outside a git work tree, without git, or before the first commit the commit is
    ``"unknown"``. Read-only (``GIT_OPTIONAL_LOCKS=0``: ``git status`` does not touch the index).

    Parameters
    ----------
    cwd : str or Path, optional
        Directory inside the work tree; default the directory of the vsplan package.

    Returns
    -------
    commit : str
        ``git rev-parse HEAD``, or ``"unknown"``.
    dirty : str
        ``"true"``, ``"false"``, or ``"unknown"``.
    """
    where = Path(cwd) if cwd is not None else Path(__file__).resolve().parent.parent
    if not where.is_dir():
        return "unknown", "unknown"
    commit = _git(["rev-parse", "--verify", "HEAD"], where)
    if not commit:
        return "unknown", "unknown"
    status = _git(["status", "--porcelain", "--untracked-files=no"], where)
    dirty = "unknown" if status is None else ("true" if status else "false")
    return commit, dirty


def _config_json(config: Any) -> str:
    if config is None:
        return "null"
    if isinstance(config, str):
        return config
    if hasattr(config, "model_dump"):  # a pydantic model, without importing pydantic here
        config = config.model_dump(mode="json")
    return json.dumps(to_jsonable_config(config), sort_keys=True, default=str)


def to_jsonable_config(obj: Any) -> Any:
    """Config-friendly JSON conversion: like :func:`~vsplan.logging.schemas.to_jsonable`, but paths
    and other objects become strings and NaN becomes null."""
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable_config(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable_config(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    try:
        return to_jsonable(obj, nan_to_null=True)
    except SchemaError:
        return str(obj)


def run_metadata(
    stage: str,
    config: Any = None,
    seed: int | None = None,
    extra: Mapping[str, str] | None = None,
) -> dict[str, str]:
    """The ``vsplan.run`` metadata record: everything needed to reproduce a stage's log.

    Contains no wall-clock time, so identical runs give byte-identical logs.

    Parameters
    ----------
    stage : str
        Pipeline stage name (``"calibrate"``, ``"plan"``, ``"servo"``, ...).
    config : Any, optional
        The resolved configuration: a JSON string, a mapping, or a pydantic model.
    seed : int, optional
        Random seed of the run.
    extra : mapping of str to str, optional
        Additional entries (override the defaults).

    Returns
    -------
    dict of str to str
        Keys ``stage``, ``config`` (JSON), ``seed``, ``vsplan_version``, ``git_commit``,
        ``git_dirty``, ``python_version``, ``mcap_library``, plus ``extra``.
    """
    if not isinstance(stage, str) or not stage:
        raise ValueError(f"stage must be a non-empty string, got {stage!r}")
    commit, dirty = git_commit()
    out = {
        "stage": stage,
        "config": _config_json(config),
        "seed": "" if seed is None else str(int(seed)),
        "vsplan_version": vsplan_version(),
        "git_commit": commit,
        "git_dirty": dirty,
        "python_version": platform.python_version(),
        "mcap_library": LIBRARY_IDENTIFIER,
    }
    for k, v in (extra or {}).items():
        out[str(k)] = str(v)
    return out


def _check_metadata(name: str, data: Mapping[str, str]) -> dict[str, str]:
    if not isinstance(name, str) or not name:
        raise ValueError(f"metadata name must be a non-empty string, got {name!r}")
    out: dict[str, str] = {}
    for k, v in data.items():
        if not isinstance(k, str) or not isinstance(v, str):
            raise TypeError(f"metadata {name!r}: keys and values must be str, got {k!r}: {type(v).__name__}")
        out[k] = v
    return out


def publish(partial: Path, final: Path, overwrite: bool) -> None:
    """Give the finished ``partial`` file its ``final`` name, atomically.

    Without ``overwrite`` a hard link refuses atomically to replace an existing file (falls back to
    check-then-rename on file systems without hard links).

    Raises
    ------
    LogExistsError
        ``final`` exists and ``overwrite`` is False; ``partial`` is kept.
    """
    if overwrite:
        os.replace(partial, final)
        return
    try:
        os.link(partial, final)
    except FileExistsError:
        raise LogExistsError(final, f"the finished log was kept as {partial}") from None
    except OSError:
        if final.exists():
            raise LogExistsError(final, f"the finished log was kept as {partial}") from None
        os.rename(partial, final)
        return
    os.unlink(partial)


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class McapLogWriter:
    """Context manager writing one stage's MCAP log crash-safely.

    Parameters
    ----------
    path : str or Path
        Final path of the log (``.mcap``). While writing, the file is ``<path>.partial``.
    stage : str, optional
        If given, a ``vsplan.run`` metadata record (see :func:`run_metadata`) is written at open.
    config : Any, optional
        Resolved configuration stored in the ``vsplan.run`` record.
    seed : int, optional
        Seed stored in the ``vsplan.run`` record.
    overwrite : bool, optional
        Replace an existing final file. Default False: :class:`LogExistsError` at open (and at
        close, if the file appeared meanwhile).
    flush_interval_s : float, optional
        Close the open chunk once it spans more than this much simulated time (s). Default 1.0.
    chunk_size : int, optional
        Close the open chunk once its uncompressed size exceeds this many bytes. Default 1 MiB.
    compression : {"zstd", "lz4", "none"}, optional
        Chunk compression. Default zstd.
    fsync : bool, optional
        Also ``os.fsync`` at every chunk boundary (survives power loss, not only a killed
        process). Default False; the file is always fsynced once before it is renamed.
    live : LiveServer, optional
        Also send every message to this Foxglove WebSocket server; default the server of the
        enclosing :func:`vsplan.logging.live.live_view`, if any.

    Examples
    --------
    >>> with McapLogWriter("runs/plan.mcap", stage="plan", config=cfg, seed=0) as log:  # doctest: +SKIP
    ...     log.write("/servo/camera/image", COMPRESSED_IMAGE, t, compressed_image_msg(t, "cam", rgb))
    """

    def __init__(
        self,
        path: str | Path,
        *,
        stage: str | None = None,
        config: Any = None,
        seed: int | None = None,
        overwrite: bool = False,
        flush_interval_s: float = 1.0,
        chunk_size: int = 1024 * 1024,
        compression: str = "zstd",
        fsync: bool = False,
        live: LiveServer | None = None,
    ) -> None:
        if not flush_interval_s > 0:
            raise ValueError(f"flush_interval_s must be > 0, got {flush_interval_s!r}")
        if int(chunk_size) <= 0:
            raise ValueError(f"chunk_size must be > 0, got {chunk_size!r}")
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {sorted(_COMPRESSION)}, got {compression!r}")
        self._path = Path(path)
        self._partial = partial_path(self._path)
        self._stage = stage
        self._config = config
        self._seed = seed
        self._overwrite = overwrite
        self._flush_interval_s = float(flush_interval_s)
        self._chunk_size = int(chunk_size)
        self._compression = compression
        self._fsync = fsync
        self._live = live if live is not None else active_live_server()
        self._fh: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._closed = False
        self._schema_ids: dict[str, int] = {}
        self._schema_info: dict[str, tuple[bool, bool]] = {}
        self._schema_data: dict[str, tuple[str, str, bytes]] = {}  # name -> (name, encoding, data)
        self._channels: dict[str, tuple[int, str]] = {}  # topic -> (channel id, schema name)
        self._chunk_t0: float | None = None  # simulated time span of the open chunk
        self._chunk_t1: float | None = None
        self._message_count = 0
        self._chunk_boundaries = 0
        self._force_chunk = self._chunk_flusher()

    # -- properties ------------------------------------------------------------------------------

    @property
    def path(self) -> Path:
        """Final path of the log."""
        return self._path

    @property
    def partial_path(self) -> Path:
        """Temporary path written to until the log is finished."""
        return self._partial

    @property
    def message_count(self) -> int:
        """Messages written so far."""
        return self._message_count

    @property
    def forced_chunk_boundaries(self) -> int:
        """Chunks closed because of ``flush_interval_s`` or :meth:`flush`."""
        return self._chunk_boundaries

    # -- open / close ----------------------------------------------------------------------------

    def __enter__(self) -> McapLogWriter:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc is None:
            self.close()
        else:
            self.abort(exc)

    def open(self) -> McapLogWriter:
        """Create ``<path>.partial`` and start the MCAP file (called by ``__enter__``).

        A stale ``.partial`` left by an earlier crash is replaced.
        """
        if self._writer is not None or self._closed:
            raise RuntimeError(f"{self._path}: McapLogWriter can be opened only once")
        if self._path.exists() and not self._overwrite:
            raise LogExistsError(self._path)
        self._path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self._partial, "wb")  # closed in close() / abort()
        try:
            self._writer = Writer(
                self._fh,
                chunk_size=self._chunk_size,
                compression=_COMPRESSION[self._compression],
                index_types=IndexType.ALL,
                repeat_channels=True,
                repeat_schemas=True,
                use_chunking=True,
                use_statistics=True,
                use_summary_offsets=True,
                enable_crcs=True,
                enable_data_crcs=True,
            )
            self._writer.start(profile="", library=f"vsplan/{vsplan_version()}; {LIBRARY_IDENTIFIER}")
            if self._stage is not None:
                self.add_metadata(RUN_METADATA, run_metadata(self._stage, self._config, self._seed))
            self._fh.flush()
        except BaseException:
            self._fh.close()
            self._writer = None
            self._closed = True
            raise
        return self

    def _finish_and_close(self) -> None:
        assert self._writer is not None and self._fh is not None
        try:
            self._writer.finish()
            self._fh.flush()
            os.fsync(self._fh.fileno())
        finally:
            self._fh.close()
            self._closed = True

    def close(self) -> Path:
        """Finish the file (summary, indexes, footer) and rename it to its final path.

        Returns
        -------
        Path
            The final path.

        Raises
        ------
        LogExistsError
            The final path appeared while writing and ``overwrite`` is False; the finished file is
            kept under its ``.partial`` name.
        """
        self._require_open()
        self._finish_and_close()
        publish(self._partial, self._path, self._overwrite)
        _fsync_dir(self._path.parent)
        return self._path

    def abort(self, exc: BaseException | None = None) -> Path:
        """Finish the file so that it is readable, but keep its ``.partial`` name.

        Called by ``__exit__`` when the block raised; records the exception in a
        ``vsplan.aborted`` metadata record. Never raises (the original exception matters more).

        Returns
        -------
        Path
            The ``.partial`` path.
        """
        if self._writer is None or self._closed:
            return self._partial
        try:
            detail = "" if exc is None else f"{type(exc).__name__}: {exc}"
            self.add_metadata(ABORT_METADATA, {"exception": detail[:10_000]})
        except Exception:  # best effort only
            pass
        try:
            self._finish_and_close()
        except Exception:  # the partial file stays as far as it got
            pass
        return self._partial

    def _require_open(self) -> Writer:
        if self._writer is None or self._closed:
            state = "closed" if self._closed else "not open (use it as a context manager)"
            raise RuntimeError(f"{self._path}: McapLogWriter is {state}")
        return self._writer

    # -- writing ---------------------------------------------------------------------------------

    def _chunk_flusher(self) -> Any:
        if callable(getattr(Writer, "flush", None)):
            return lambda w: w.flush()
        finalize = getattr(Writer, "_Writer__finalize_chunk", None)
        flush = getattr(Writer, "_Writer__flush", None)
        if finalize is None or flush is None:  # pragma: no cover - depends on the mcap release
            raise RuntimeError("this mcap release offers no way to close a chunk early; need mcap >= 1.1")

        def _force(w: Writer) -> None:  # pragma: no cover - only with an mcap without flush()
            finalize(w)
            flush(w)

        return _force

    def _flush_file(self) -> None:
        assert self._fh is not None
        self._fh.flush()
        if self._fsync:
            os.fsync(self._fh.fileno())

    def flush(self) -> None:
        """Close the open chunk now (if it holds messages) and flush the file to the OS."""
        writer = self._require_open()
        if self._chunk_t0 is not None:
            self._force_chunk(writer)
            self._chunk_boundaries += 1
        self._chunk_t0 = self._chunk_t1 = None
        self._flush_file()

    def _check_topic(self, topic: str, schema_name: str) -> None:
        known = self._channels.get(topic)
        if known is not None and known[1] != schema_name:
            raise SchemaError(f"topic {topic!r} already carries {known[1]}, not {schema_name}")
        if known is None and (not isinstance(topic, str) or not topic):
            raise SchemaError(f"topic must be a non-empty string, got {topic!r}")

    def _record_info(self, schema_name: str) -> tuple[bool, bool]:
        """``(is_record, has_timestamp)`` of a JSON schema (cached); SchemaError for unknown names."""
        info = self._schema_info.get(schema_name)
        if info is None:
            props = get_schema(schema_name).get("properties", {})
            info = (is_record_schema(schema_name), "timestamp" in props)
            self._schema_info[schema_name] = info
        return info

    def _channel(self, writer: Writer, topic: str, schema: tuple[str, str, bytes], message_encoding: str) -> int:
        known = self._channels.get(topic)
        if known is not None:
            return known[0]
        name = schema[0]
        schema_id = self._schema_ids.get(name)
        if schema_id is None:
            schema_id = writer.register_schema(*schema)
            self._schema_ids[name] = schema_id
            self._schema_data[name] = schema
        channel_id = writer.register_channel(topic, message_encoding, schema_id)
        self._channels[topic] = (channel_id, name)
        return channel_id

    def _encode(
        self, topic: str, schema_name: str, t_sim_s: float, message: Any
    ) -> tuple[tuple[str, str, bytes], str, bytes]:
        """``(schema, message encoding, bytes)`` of one message (see :meth:`write`)."""
        if fox.is_foxglove_message(message):
            schema = fox.schema_of(message)
            if schema[0] != schema_name:
                raise SchemaError(f"topic {topic!r}: a {schema[0]} message written as {schema_name}")
            return schema, fox.MESSAGE_ENCODING, message.encode()
        if schema_name.startswith("foxglove."):
            raise SchemaError(
                f"topic {topic!r}: {schema_name} messages are foxglove.messages objects "
                f"(see vsplan.logging.foxglove), not {type(message).__name__}"
            )
        record, has_timestamp = self._record_info(schema_name)
        msg = dict(message)
        if has_timestamp and "timestamp" not in msg:
            msg = {"timestamp": time_msg(t_sim_s), **msg}
        try:
            if record:
                msg = normalize_record(schema_name, to_jsonable(msg, nan_to_null=True))
            data = encode_message(msg, nan_to_null=record)
        except SchemaError as exc:
            raise SchemaError(f"topic {topic!r}: {exc}") from exc
        schema = self._schema_data.get(schema_name) or (schema_name, SCHEMA_ENCODING, schema_bytes(schema_name))
        return schema, MESSAGE_ENCODING, data

    def write(self, topic: str, schema_name: str, t_sim_s: float, message: Any) -> None:
        """Write one message; the channel and its schema are registered on a topic's first message.

        Parameters
        ----------
        topic : str
            Channel topic, e.g. ``"/servo/camera/image"``.
        schema_name : str
            A Foxglove type (``"foxglove.CompressedImage"``, ...; the message is then a
            ``foxglove.messages`` object, written with the SDK's protobuf schema and encoding) or a
            vsplan record schema declared with :func:`~vsplan.logging.schemas.define_record_schema`
            (the message is then a mapping, written as JSON). A topic keeps its first schema.
        t_sim_s : float
            Simulated time (s): ``log_time = publish_time = round(t_sim_s * 1e9)`` ns.
        message : foxglove.messages object or mapping
            For records numpy values are converted, a missing ``timestamp`` is filled in from
            ``t_sim_s``, NaN becomes null, multi-dimensional arrays are flattened and all fields
            are checked.

        Raises
        ------
        SchemaError
            Unknown schema, a topic reused with another schema, or a message that does not fit.
            Nothing is written then (not even the channel).
        """
        writer = self._require_open()
        assert self._fh is not None
        log_time = time_ns(t_sim_s)
        self._check_topic(topic, schema_name)
        schema, encoding, data = self._encode(topic, schema_name, t_sim_s, message)
        before = self._fh.tell()
        channel_id = self._channel(writer, topic, schema, encoding)
        writer.add_message(channel_id, log_time, data, log_time, sequence=self._message_count)
        self._message_count += 1
        if self._live is not None:
            self._live.log(topic, schema, encoding, data, log_time)
        t = float(t_sim_s)
        if self._fh.tell() != before:
            # mcap closed the chunk itself (chunk_size): it is in the stream, push it to the OS
            self._chunk_t0 = self._chunk_t1 = None
            self._flush_file()
            return
        self._chunk_t0 = t if self._chunk_t0 is None else min(self._chunk_t0, t)
        self._chunk_t1 = t if self._chunk_t1 is None else max(self._chunk_t1, t)
        if self._chunk_t1 - self._chunk_t0 >= self._flush_interval_s:
            self.flush()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write a metadata record (outside chunks, immediately flushed to the OS).

        Parameters
        ----------
        name : str
            Record name, e.g. :data:`RUN_METADATA`.
        data : mapping of str to str
        """
        writer = self._require_open()
        writer.add_metadata(name, _check_metadata(name, data))
        self._flush_file()
