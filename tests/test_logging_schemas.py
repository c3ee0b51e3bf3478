"""vsplan's record schemas of vsplan.logging (no file I/O); Foxglove types: test_logging_foxglove.py."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from vsplan.logging import schemas as sch

try:
    import jsonschema
except ImportError:  # pragma: no cover - the small validator below is used instead
    jsonschema = None

_TYPES = {
    "object": dict,
    "array": list,
    "string": str,
    "integer": int,
    "number": (int, float),
    "boolean": bool,
    "null": type(None),
}


def _mini_validate(value: object, schema: dict, path: str = "$") -> None:
    """The JSON-schema subset used by vsplan, for machines without the jsonschema package."""
    if "oneOf" in schema:
        matches = [s for s in schema["oneOf"] if "const" in s and s["const"] == value]
        assert len(matches) == 1, f"{path}: {value!r} matches {len(matches)} of oneOf"
        return
    types = schema.get("type")
    if types is not None:
        types = types if isinstance(types, list) else [types]
        ok = any(
            isinstance(value, _TYPES[t]) and not (t in ("integer", "number") and isinstance(value, bool)) for t in types
        )
        assert ok, f"{path}: {value!r} is not {types}"
    if "minimum" in schema:
        assert value >= schema["minimum"], path
    if "maximum" in schema:
        assert value <= schema["maximum"], path
    if isinstance(value, dict):
        props = schema.get("properties", {})
        for key in schema.get("required", []):
            assert key in value, f"{path}: missing {key}"
        if schema.get("additionalProperties") is False:
            assert set(value) <= set(props), f"{path}: extra keys {set(value) - set(props)}"
        for key, sub in props.items():
            if key in value:
                _mini_validate(value[key], sub, f"{path}.{key}")
    if isinstance(value, list):
        assert len(value) >= schema.get("minItems", 0), path
        assert len(value) <= schema.get("maxItems", len(value)), path
        for i, v in enumerate(value):
            _mini_validate(v, schema.get("items", {}), f"{path}[{i}]")


def validate_message(schema_name: str, msg: dict) -> None:
    """Validate ``msg`` (after the JSON round trip the writer does) against its registered schema."""
    schema = sch.get_schema(schema_name)
    value = json.loads(sch.encode_message(msg, nan_to_null=sch.is_record_schema(schema_name)))
    if jsonschema is not None:
        jsonschema.Draft202012Validator.check_schema(schema)
        jsonschema.validate(value, schema)
    _mini_validate(value, schema)


_validate = validate_message


def test_time_conversion_rounds_and_carries() -> None:
    assert sch.time_msg(0.0) == {"sec": 0, "nsec": 0}
    assert sch.time_msg(1.5) == {"sec": 1, "nsec": 500_000_000}
    assert sch.time_msg(0.04 * 3) == {"sec": 0, "nsec": 120_000_000}
    assert sch.time_msg(2.9999999999) == {"sec": 3, "nsec": 0}  # rounds to the ns, carries into sec
    assert sch.time_ns(12.345678901) == 12_345_678_901
    assert sch.time_from_msg(sch.time_msg(7.25)) == pytest.approx(7.25)
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(sch.SchemaError):
            sch.time_ns(bad)


def test_record_schema_builder_and_checks() -> None:
    name = "vsplan.TestSchemasRecord"
    schema = sch.define_record_schema(
        name,
        {
            "s": "number",
            "q": "number[6]",
            "pts": "number[][2]",
            "M": "number[2][3]",
            "label": "string",
            "k": "integer",
            "ok": "boolean",
        },
    )
    assert schema["title"] == name and schema["additionalProperties"] is False
    assert schema["properties"]["pts"][sch.SPEC_KEYWORD] == "number[][2]"
    assert schema["properties"]["M"]["minItems"] == 6
    assert sch.define_record_schema(name, sch.record_fields(name)) == schema  # same definition: no-op
    with pytest.raises(sch.SchemaError, match="already defined"):
        sch.define_record_schema(name, {"s": "integer"})
    values = {
        "s": np.float64(np.nan),
        "q": np.arange(6.0),
        "pts": np.array([[1.0, 2.0], [3.0, 4.0], [5.0, np.inf]]),
        "M": np.arange(6.0).reshape(2, 3),
        "label": "a",
        "k": np.int64(3),
        "ok": np.True_,
    }
    msg = sch.record_msg(name, 0.2, values)
    assert msg["timestamp"] == {"sec": 0, "nsec": 200_000_000}
    assert msg["s"] is None and msg["k"] == 3 and msg["ok"] is True
    assert msg["pts"] == [1.0, 2.0, 3.0, 4.0, 5.0, None]  # row-major, inf -> null
    assert msg["M"] == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    clean = sch.record_msg(name, 0.2, {**values, "s": 1.0, "pts": np.zeros((2, 2))})
    _validate(name, clean)
    assert sch.record_msg(name, 0.2, {**values, "pts": msg["pts"]}) == msg  # already flat: accepted
    with pytest.raises(sch.SchemaError, match="length 6"):
        sch.record_msg(name, 0.0, {**values, "q": [1.0, 2.0]})
    with pytest.raises(sch.SchemaError, match="does not fit"):
        sch.record_msg(name, 0.0, {**values, "pts": [1.0, 2.0, 3.0]})
    with pytest.raises(sch.SchemaError, match="length 2 at dim 1"):
        sch.record_msg(name, 0.0, {**values, "pts": np.zeros((3, 3))})
    with pytest.raises(sch.SchemaError, match="missing"):
        sch.record_msg(name, 0.0, {"s": 1.0})
    with pytest.raises(sch.SchemaError, match="unexpected"):
        sch.record_msg(name, 0.0, {**values, "extra": 1})
    with pytest.raises(sch.SchemaError, match="integer"):
        sch.record_msg(name, 0.0, {**values, "k": 1.5})
    for bad in ("float", "number[x]", "number[2", "", "number[3][]", "number[0]"):
        with pytest.raises(sch.SchemaError):
            sch.parse_field_spec(bad)
    assert sch.parse_field_spec("number[][3]") == sch.FieldSpec("number", (None, 3))
    with pytest.raises(sch.SchemaError, match="reserved"):
        sch.define_record_schema("vsplan.TestReserved", {"timestamp": "number"})


_FOXGLOVE_TYPES = {"boolean", "string", "number", "integer", "object", "array"}


def _foxglove_parsable(schema: dict, path: str) -> None:
    """The constraints of Foxglove's JSON-schema parser (mcap-support parseJsonSchema): objects with
    properties; each field a numeric-const oneOf or a single type string; base64 the only
    contentEncoding; array items of a scalar type or objects, never arrays or null."""
    assert schema.get("type") == "object" and isinstance(schema.get("properties"), dict), path
    for name, field in schema["properties"].items():
        where = f"{path}.{name}"
        if "oneOf" in field:
            assert all(isinstance(alt.get("const"), int) for alt in field["oneOf"]), where
            continue
        assert isinstance(field.get("type"), str) and field["type"] in _FOXGLOVE_TYPES, where
        if field["type"] == "string":
            assert field.get("contentEncoding") in (None, "base64"), where
        elif field["type"] == "object":
            _foxglove_parsable(field, where)
        elif field["type"] == "array":
            item = field["items"]
            assert isinstance(item.get("type"), str) and item["type"] in _FOXGLOVE_TYPES - {"array"}, where
            if item["type"] == "object":
                _foxglove_parsable(item, where + "[]")
            assert item.get("contentEncoding") is None, where


def test_every_schema_is_parsable_by_foxglove() -> None:
    sch.define_record_schema(
        "vsplan.TestFoxgloveRecord", {"a": "number", "b": "number[][2]", "c": "integer[3][3]", "d": "string[]"}
    )
    for name in sch.schema_names():
        _foxglove_parsable(sch.get_schema(name), name)
    with pytest.raises(AssertionError):  # the checker does reject what Foxglove rejects
        _foxglove_parsable({"type": "object", "properties": {"x": {"type": ["number", "null"]}}}, "bad")
    with pytest.raises(AssertionError):
        _foxglove_parsable(
            {"type": "object", "properties": {"x": {"type": "array", "items": {"type": "array"}}}}, "bad"
        )


def test_record_fields_from_example() -> None:
    fields = sch.record_fields_from_example(
        {"e": np.zeros(6), "n": 3, "name": "x", "M": np.eye(3), "flag": True, "ids": np.arange(4)}
    )
    assert fields == {
        "e": "number[6]",
        "n": "integer",
        "name": "string",
        "M": "number[3][3]",
        "flag": "boolean",
        "ids": "integer[4]",
    }


def test_to_jsonable_strict_about_nan_unless_asked() -> None:
    assert sch.to_jsonable({"a": np.array([1.0, np.nan])}, nan_to_null=True) == {"a": [1.0, None]}
    with pytest.raises(sch.SchemaError, match="non-finite"):
        sch.to_jsonable({"a": np.array([1.0, np.inf])})
    with pytest.raises(sch.SchemaError):
        sch.to_jsonable({1: 2})
    assert sch.encode_message({"a": (1, 2), "b": np.float32(0.5)}) == b'{"a":[1,2],"b":0.5}'


def test_unknown_schema_error_lists_known_names() -> None:
    sch.define_record_schema("vsplan.TestKnownName", {"a": "number"})
    with pytest.raises(sch.SchemaError, match="vsplan.TestKnownName"):
        sch.get_schema("vsplan.DoesNotExist")


def test_no_foxglove_schema_is_defined_by_hand() -> None:
    """The Foxglove types come from the SDK: no vsplan JSON schema is named foxglove.*, and no source file
    under vsplan/ spells out a Foxglove message layout (the JSON-schema keys of a hand-written copy)."""
    from pathlib import Path

    import vsplan

    assert not [n for n in sch.schema_names() if n.startswith("foxglove.")]
    root = Path(vsplan.__file__).parent
    for path in root.rglob("*.py"):
        text = path.read_text()
        for marker in ('"title": "foxglove.', "'title': 'foxglove.", '"foxglove.Point2"', '"foxglove.Color",'):
            assert marker not in text, f"{path}: {marker}"


def test_logging_imports_no_pybullet_nor_planning_or_control() -> None:
    code = (
        "import sys, vsplan.logging, vsplan.logging.doctor, vsplan.logging.reader;"
        "bad = [m for m in sys.modules if m == 'pybullet' or m.startswith(('vsplan.planning', 'vsplan.control',"
        " 'vsplan.sim', 'vsplan.servo'))];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
