"""vsplan's own record schemas (JSON Schema, JSON messages) and the simulated-time helpers.

vsplan's flat records (``vsplan.PlanState``, ``vsplan.ServoState``, ...) are JSON-encoded (message encoding
``"json"``) and described by a JSON Schema (schema encoding ``"jsonschema"``), declared by the stages with
:func:`define_record_schema` from a compact field specification (see :func:`parse_field_spec`). The
Foxglove-typed topics (images, calibration, annotations, transforms, poses, scene) are not described here:
they are built with the Foxglove SDK's own message types and schemas (:mod:`vsplan.logging.foxglove`).

Times are *simulated* time in seconds. :func:`time_msg` turns them into ``{"sec", "nsec"}`` times and
:func:`time_ns` into the integer nanoseconds used for MCAP ``log_time`` / ``publish_time``.

This module imports neither PyBullet nor anything of planning or control.
"""

from __future__ import annotations

import copy
import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from vsplan.errors import SchemaError

SCHEMA_ENCODING = "jsonschema"
"""MCAP schema encoding of every vsplan schema."""

MESSAGE_ENCODING = "json"
"""MCAP message encoding of every vsplan channel."""

PLAN_FEATURES = "vsplan.PlanFeatures"
PLAN_STATE = "vsplan.PlanState"
SERVO_STATE = "vsplan.ServoState"
SERVO_OUTCOME = "vsplan.ServoOutcome"
CALIBRATION = "vsplan.Calibration"


# --------------------------------------------------------------------------------------------------
# time


def time_ns(t_sim_s: float) -> int:
    """Simulated time in seconds -> integer nanoseconds (rounded to the nearest ns).

    Parameters
    ----------
    t_sim_s : float
        Simulated time (s), finite and >= 0.

    Returns
    -------
    int
        Nanoseconds, suitable for MCAP ``log_time`` and ``publish_time``.
    """
    t = float(t_sim_s)
    if not math.isfinite(t) or t < 0.0:
        raise SchemaError(f"simulated time must be finite and >= 0 s, got {t_sim_s!r}")
    return round(t * 1e9)


def time_msg(t_sim_s: float) -> dict[str, int]:
    """Simulated time in seconds -> Foxglove time ``{"sec": int, "nsec": int}``, ``0 <= nsec < 1e9``."""
    sec, nsec = divmod(time_ns(t_sim_s), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def time_from_msg(stamp: Mapping[str, int]) -> float:
    """Foxglove time ``{"sec", "nsec"}`` -> seconds (float)."""
    return int(stamp["sec"]) + int(stamp["nsec"]) * 1e-9


# --------------------------------------------------------------------------------------------------
# vsplan's record schemas (JSON Schema); Foxglove-typed messages come from the SDK (vsplan.logging.foxglove)


def _time_schema(description: str) -> dict[str, Any]:
    return {
        "type": "object",
        "title": "time",
        "description": description,
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
        },
        "required": ["sec", "nsec"],
    }


_REGISTRY: dict[str, dict[str, Any]] = {}

# name -> parsed field specs, for schemas made by define_record_schema
_RECORDS: dict[str, dict[str, FieldSpec]] = {}


# --------------------------------------------------------------------------------------------------
# registry


def schema_names() -> list[str]:
    """Names of all registered record schemas, in registration order."""
    return list(_REGISTRY)


def get_schema(name: str) -> dict[str, Any]:
    """A deep copy of the registered JSON schema ``name``.

    Raises
    ------
    SchemaError
        If no schema of that name is registered.
    """
    try:
        return copy.deepcopy(_REGISTRY[name])
    except KeyError:
        raise SchemaError(
            f"unknown schema {name!r}; registered: {', '.join(_REGISTRY)} "
            "(declare vsplan records with define_record_schema)"
        ) from None


def schema_bytes(name: str) -> bytes:
    """The registered schema ``name`` serialized as UTF-8 JSON (the MCAP Schema record's data)."""
    return json.dumps(_REGISTRY[name] if name in _REGISTRY else get_schema(name), sort_keys=True).encode()


def register_schema(name: str, schema: Mapping[str, Any]) -> None:
    """Register an arbitrary JSON schema under ``name``.

    Registering the same name again with an identical schema is a no-op; with a different schema
    it is an error (two stages must not disagree on what a name means).

    Parameters
    ----------
    name : str
        Schema name as written to the MCAP Schema record, e.g. ``"vsplan.PlanState"``.
    schema : mapping
        A JSON schema of ``"type": "object"``.
    """
    if not isinstance(name, str) or not name:
        raise SchemaError(f"schema name must be a non-empty string, got {name!r}")
    schema = copy.deepcopy(dict(schema))
    if schema.get("type") != "object":
        raise SchemaError(f"schema {name!r}: top-level type must be 'object', got {schema.get('type')!r}")
    try:
        json.dumps(schema)
    except (TypeError, ValueError) as exc:
        raise SchemaError(f"schema {name!r} is not JSON-serializable: {exc}") from exc
    old = _REGISTRY.get(name)
    if old is not None:
        if old != schema:
            raise SchemaError(f"schema {name!r} is already registered with a different definition")
        return
    _REGISTRY[name] = schema


def is_record_schema(name: str) -> bool:
    """True if ``name`` was declared with :func:`define_record_schema`."""
    return name in _RECORDS


# --------------------------------------------------------------------------------------------------
# flat vsplan records

_SPEC_RE = re.compile(r"^(number|integer|string|boolean)((?:\[\d*\])*)$")
_DIM_RE = re.compile(r"\[(\d*)\]")

SPEC_KEYWORD = "x-vsplan-spec"
"""Schema keyword (ignored by Foxglove and JSON-schema validators) holding a record field's spec."""


@dataclass(frozen=True)
class FieldSpec:
    """A parsed field specification of a flat record.

    Attributes
    ----------
    base : str
        ``"number"``, ``"integer"``, ``"string"`` or ``"boolean"``.
    shape : tuple of (int or None)
        Array dimensions, outermost first; ``None`` (only allowed first) is a free length;
        ``()`` is a scalar.
    """

    base: str
    shape: tuple[int | None, ...]

    def __str__(self) -> str:
        return self.base + "".join(f"[{'' if d is None else d}]" for d in self.shape)

    @property
    def inner_size(self) -> int:
        """Number of values per entry of the first dimension (1 for scalars and 1-D arrays)."""
        n = 1
        for d in self.shape[1:]:
            n *= int(d)  # type: ignore[arg-type]  # only the first dim may be None
        return n

    @property
    def size(self) -> int | None:
        """Total number of values, None if the first dimension is free."""
        if not self.shape:
            return 1
        return None if self.shape[0] is None else self.shape[0] * self.inner_size


def parse_field_spec(spec: str) -> FieldSpec:
    """Parse a field specification string.

    The grammar is ``BASE DIMS`` with ``BASE`` one of ``number`` (float; NaN/inf are stored as JSON
    ``null``), ``integer``, ``string``, ``boolean`` and ``DIMS`` zero or more ``[N]`` (fixed length),
    outermost first; the first dimension may be ``[]`` (any length). Examples: ``"number"``,
    ``"integer"``, ``"number[6]"`` (a 6-vector), ``"number[3][3]"`` (a 3x3 matrix),
    ``"number[][2]"`` (N image points), ``"string[]"``.

    Arrays of two or more dimensions are stored flattened in row-major (C) order, because
    Foxglove's JSON-schema support has no arrays of arrays; the spec is kept in the schema
    (keyword ``x-vsplan-spec``) so that :meth:`vsplan.logging.reader.McapLog.array` can restore
    the shape.

    Parameters
    ----------
    spec : str

    Returns
    -------
    FieldSpec
    """
    if not isinstance(spec, str):
        raise SchemaError(f"field spec must be a string, got {spec!r}")
    m = _SPEC_RE.match(spec.replace(" ", ""))
    if m is None:
        raise SchemaError(f"bad field spec {spec!r}: expected number|integer|string|boolean followed by [N] or [] dims")
    dims = tuple(int(d) if d else None for d in _DIM_RE.findall(m.group(2)))
    if any(d is None for d in dims[1:]):
        raise SchemaError(f"bad field spec {spec!r}: only the first dimension may be free ([])")
    if any(d == 0 for d in dims):
        raise SchemaError(f"bad field spec {spec!r}: dimensions must be > 0")
    return FieldSpec(m.group(1), dims)


def _field_json_schema(spec: FieldSpec, note: str = "") -> dict[str, Any]:
    """JSON schema of one record field, in the subset Foxglove understands (no null, no nested arrays).

    ``note`` (e.g. when a value is null because it was not computed) is appended to the description.
    """
    if not spec.shape:
        out: dict[str, Any] = {"type": spec.base}
        desc = f"{spec}" + (" (null stands for NaN)" if spec.base == "number" else "")
    else:
        out = {"type": "array", "items": {"type": spec.base}}
        if spec.size is not None:
            out["minItems"] = out["maxItems"] = spec.size
        desc = f"{spec}" + (", flattened in row-major order" if len(spec.shape) > 1 else "")
        desc += " (null stands for NaN)" if spec.base == "number" else ""
    out["description"] = desc + (f"; {note}" if note else "")
    out[SPEC_KEYWORD] = str(spec)
    return out


def define_record_schema(
    name: str, fields: Mapping[str, str | tuple[str, str]], description: str = ""
) -> dict[str, Any]:
    """Declare (and register) the schema of a flat vsplan record.

    Every record also has a ``timestamp`` field (Foxglove time of the simulated time), filled in by
    :meth:`vsplan.logging.writer.McapLogWriter.write` when the message lacks it. All fields are
    required and no other field is allowed. Number fields hold ``null`` where the value was NaN
    or infinite (JSON has no NaN; the schema still says ``"number"``, the only form Foxglove
    accepts).

    Parameters
    ----------
    name : str
        Schema name, conventionally ``"vsplan.<Name>"`` (e.g. :data:`PLAN_STATE`).
    fields : mapping of str to (str or (str, str))
        Field name -> field specification (see :func:`parse_field_spec`), in display order, or
        ``(spec, note)``: the note is added to the field's description, e.g. to say when the value is
        null because it was not computed.
    description : str, optional
        Free text stored in the schema.

    Returns
    -------
    dict
        The JSON schema (a copy).

    Raises
    ------
    SchemaError
        Bad field names or specs, or ``name`` already registered with other fields.
    """
    if not fields:
        raise SchemaError(f"record schema {name!r} needs at least one field")
    parsed: dict[str, FieldSpec] = {}
    notes: dict[str, str] = {}
    for fname, entry in fields.items():
        if not isinstance(fname, str) or not re.match(r"^[A-Za-z_][A-Za-z0-9_]*$", fname):
            raise SchemaError(f"record schema {name!r}: bad field name {fname!r} (use identifiers)")
        if fname == "timestamp":
            raise SchemaError(f"record schema {name!r}: 'timestamp' is reserved (it is always present)")
        spec, notes[fname] = (entry, "") if isinstance(entry, str) else entry
        parsed[fname] = parse_field_spec(spec)
    properties: dict[str, Any] = {"timestamp": _time_schema("Simulated time of the record")}
    for fname, fspec in parsed.items():
        properties[fname] = _field_json_schema(fspec, notes[fname])
    schema = {
        "title": name,
        "description": description or f"vsplan flat record {name}",
        "type": "object",
        "properties": properties,
        "required": list(properties),
        "additionalProperties": False,
    }
    old = _RECORDS.get(name)
    if old is not None and old != parsed:
        raise SchemaError(
            f"record schema {name!r} is already defined with fields "
            f"{ {k: str(v) for k, v in old.items()} }, not { {k: str(v) for k, v in parsed.items()} }"
        )
    register_schema(name, schema)
    _RECORDS[name] = parsed
    return copy.deepcopy(schema)


def record_fields(name: str) -> dict[str, str]:
    """The field specifications of record schema ``name`` (without ``timestamp``)."""
    if name not in _RECORDS:
        raise SchemaError(f"{name!r} is not a record schema declared with define_record_schema")
    return {k: str(v) for k, v in _RECORDS[name].items()}


def field_specs_of_schema(schema: Mapping[str, Any]) -> dict[str, FieldSpec]:
    """Field specs stored in a record schema's JSON (e.g. read back from a file), by field name."""
    out: dict[str, FieldSpec] = {}
    for fname, prop in schema.get("properties", {}).items():
        if isinstance(prop, Mapping) and isinstance(prop.get(SPEC_KEYWORD), str):
            out[fname] = parse_field_spec(prop[SPEC_KEYWORD])
    return out


def record_fields_from_example(example: Mapping[str, Any]) -> dict[str, str]:
    """Infer field specifications from an example record (fixed lengths taken from the example).

    Parameters
    ----------
    example : mapping
        Field name -> Python/numpy scalar, string, or (nested) array.

    Returns
    -------
    dict of str to str
        Suitable for :func:`define_record_schema`. Change the first dim to ``[]`` where the
        length varies.
    """
    out: dict[str, str] = {}
    for key, value in example.items():
        if key == "timestamp":
            continue
        if isinstance(value, str):
            out[key] = "string"
            continue
        arr = np.asarray(value)
        if arr.dtype.kind == "b":
            base = "boolean"
        elif arr.dtype.kind in "iu":
            base = "integer"
        elif arr.dtype.kind == "f":
            base = "number"
        elif arr.dtype.kind == "U":
            base = "string"
        else:
            raise SchemaError(f"field {key!r}: cannot infer a spec from {type(value).__name__} {value!r}")
        out[key] = base + "".join(f"[{d}]" for d in arr.shape)
    return out


def _check_scalar(path: str, spec: FieldSpec, value: Any) -> None:
    if spec.base == "number":
        ok = value is None or (isinstance(value, int | float) and not isinstance(value, bool))
    elif spec.base == "integer":
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif spec.base == "string":
        ok = isinstance(value, str)
    else:
        ok = isinstance(value, bool)
    if not ok:
        raise SchemaError(f"{path}: expected {spec.base} for spec {spec}, got {value!r}")


def _flatten_nested(path: str, spec: FieldSpec, value: Any, depth: int, out: list[Any]) -> None:
    if depth == len(spec.shape):
        _check_scalar(path, spec, value)
        out.append(value)
        return
    if not isinstance(value, list):
        raise SchemaError(f"{path}: expected an array at dim {depth} for spec {spec}, got {type(value).__name__}")
    want = spec.shape[depth]
    if want is not None and len(value) != want:
        raise SchemaError(f"{path}: expected length {want} at dim {depth} for spec {spec}, got {len(value)}")
    for i, v in enumerate(value):
        _flatten_nested(f"{path}[{i}]", spec, v, depth + 1, out)


def normalize_field(path: str, spec: FieldSpec, value: Any) -> Any:
    """Check one JSON-ready field value against ``spec``; return its stored form.

    Scalars are returned as they are; arrays as flat lists (row-major). A multi-dimensional field
    may be given nested (``[[u, v], ...]``) or already flat (length a multiple of the inner size).

    Raises
    ------
    SchemaError
        Wrong type or shape; the message names ``path``.
    """
    if not spec.shape:
        _check_scalar(path, spec, value)
        return value
    if not isinstance(value, list):
        raise SchemaError(f"{path}: expected an array for spec {spec}, got {type(value).__name__}")
    if len(spec.shape) > 1 and all(not isinstance(v, list) for v in value):
        size, inner = spec.size, spec.inner_size
        if (size is not None and len(value) != size) or (size is None and len(value) % inner):
            raise SchemaError(f"{path}: flat array of length {len(value)} does not fit spec {spec}")
        for i, v in enumerate(value):
            _check_scalar(f"{path}[{i}]", spec, v)
        return list(value)
    out: list[Any] = []
    _flatten_nested(path, spec, value, 0, out)
    return out


def normalize_record(name: str, message: Mapping[str, Any]) -> dict[str, Any]:
    """Check a JSON-ready record (after :func:`to_jsonable`) against record schema ``name`` and
    return its stored form (multi-dimensional arrays flattened row-major).

    Raises
    ------
    SchemaError
        Missing or unexpected fields, wrong types or array lengths; the message names the field.
    """
    fields = _RECORDS.get(name)
    if fields is None:
        raise SchemaError(f"{name!r} is not a record schema declared with define_record_schema")
    keys = set(message)
    missing = [k for k in ("timestamp", *fields) if k not in keys]
    extra = sorted(keys - set(fields) - {"timestamp"})
    if missing or extra:
        raise SchemaError(f"record {name}: missing fields {missing}, unexpected fields {extra}")
    out: dict[str, Any] = {"timestamp": message["timestamp"]}
    for fname, spec in fields.items():
        out[fname] = normalize_field(f"{name}.{fname}", spec, message[fname])
    return out


def record_msg(name: str, t_sim_s: float, values: Mapping[str, Any]) -> dict[str, Any]:
    """Build a checked record of schema ``name`` in its stored (JSON-ready, flattened) form.

    Parameters
    ----------
    name : str
        A schema declared with :func:`define_record_schema`.
    t_sim_s : float
        Simulated time (s) -> ``timestamp``.
    values : mapping
        Field values; numpy arrays and scalars are converted, NaN/inf become ``null``.

    Returns
    -------
    dict
    """
    msg = {"timestamp": time_msg(t_sim_s), **to_jsonable(dict(values), nan_to_null=True)}
    return normalize_record(name, msg)


# --------------------------------------------------------------------------------------------------
# JSON conversion


def _clean_floats(obj: Any, nan_to_null: bool) -> Any:
    if isinstance(obj, float):
        if math.isfinite(obj):
            return obj
        if nan_to_null:
            return None
        raise SchemaError(f"non-finite number {obj!r} in a message whose schema does not allow null")
    if isinstance(obj, list):
        return [_clean_floats(v, nan_to_null) for v in obj]
    return obj


def to_jsonable(obj: Any, nan_to_null: bool = False) -> Any:
    """Recursively convert numpy arrays/scalars and tuples to JSON-ready Python objects.

    Parameters
    ----------
    obj : Any
        Dicts (string keys), lists, tuples, numpy arrays and scalars, Python scalars, None.
    nan_to_null : bool, optional
        Map NaN and +-inf to ``None`` (JSON ``null``). If False (the default), a non-finite float
        raises :class:`SchemaError` (JSON has no NaN).

    Returns
    -------
    Any
    """
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise SchemaError(f"message keys must be strings, got {k!r}")
            out[k] = to_jsonable(v, nan_to_null)
        return out
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind == "f":
            if np.all(np.isfinite(obj)):
                return obj.tolist()
            return _clean_floats(obj.tolist(), nan_to_null)
        if obj.dtype.kind in "biuU":
            return obj.tolist()
        return [to_jsonable(v, nan_to_null) for v in obj.tolist()]
    if isinstance(obj, list | tuple):
        return [to_jsonable(v, nan_to_null) for v in obj]
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item(), nan_to_null)
    if isinstance(obj, float):
        return _clean_floats(obj, nan_to_null)
    if obj is None or isinstance(obj, bool | int | str):
        return obj
    raise SchemaError(f"cannot encode {type(obj).__name__} {obj!r} as JSON")


def encode_message(message: Mapping[str, Any], nan_to_null: bool = False) -> bytes:
    """Encode a message as compact UTF-8 JSON (strict: no NaN); see :func:`to_jsonable`."""
    return json.dumps(to_jsonable(dict(message), nan_to_null), separators=(",", ":"), allow_nan=False).encode()
