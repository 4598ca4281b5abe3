"""Versioned Arrow schemas of every stage's output, read from ``schemas/*.json``.

A schema file is ``{"name": ..., "version": N, "description": ..., "fields": [{"name", "type",
"nullable", "description"}]}``. Types are written as Arrow's aliases (``int64``, ``float32``,
``string``, ``binary``, ``bool``) composed with ``list<T>``, ``fixed_size_list<T, N>`` and
``struct<name: T, ...>``.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Any

import pyarrow as pa

from annotator.errors import SchemaError

SCHEMA_DIR = Path(__file__).resolve().parent.parent / "schemas"
SCHEMA_VERSION_KEY = b"graphcot.schema_version"
SCHEMA_NAME_KEY = b"graphcot.schema_name"


def _split_top(text: str) -> list[str]:
    parts, depth, cur = [], 0, ""
    for ch in text:
        if ch == "<":
            depth += 1
        elif ch == ">":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append(cur.strip())
            cur = ""
        else:
            cur += ch
    if cur.strip():
        parts.append(cur.strip())
    return parts


def parse_type(text: str) -> pa.DataType:
    """Parse ``list<float32>``, ``fixed_size_list<float64, 3>``, ``struct<a: int64, b: string>``."""
    t = text.strip()
    try:
        if t.startswith("list<") and t.endswith(">"):
            return pa.list_(parse_type(t[5:-1]))
        if t.startswith("large_list<") and t.endswith(">"):
            return pa.large_list(parse_type(t[11:-1]))
        if t.startswith("fixed_size_list<") and t.endswith(">"):
            inner, size = _split_top(t[16:-1])
            return pa.list_(parse_type(inner), int(size))
        if t.startswith("struct<") and t.endswith(">"):
            fields = []
            for part in _split_top(t[7:-1]):
                name, _, sub = part.partition(":")
                fields.append(pa.field(name.strip(), parse_type(sub)))
            return pa.struct(fields)
        return pa.type_for_alias(t)
    except (ValueError, KeyError) as err:
        raise SchemaError(f"schema type '{text}' is not understood: {err}") from err


@functools.cache
def load_schema_file(name: str) -> dict[str, Any]:
    path = SCHEMA_DIR / f"{name}.json"
    try:
        return json.loads(path.read_text(encoding="utf-8"))  # type: ignore[no-any-return]
    except FileNotFoundError as err:
        raise SchemaError(f"{path}: no such schema") from err


def schema(name: str, extra_fields: list[pa.Field] | None = None) -> pa.Schema:
    """The Arrow schema ``name`` with its version in the metadata (plus optional dynamic fields)."""
    spec = load_schema_file(name)
    fields = [
        pa.field(f["name"], parse_type(f["type"]), nullable=f.get("nullable", True)) for f in spec["fields"]
    ]
    fields += extra_fields or []
    meta = {SCHEMA_NAME_KEY: name.encode(), SCHEMA_VERSION_KEY: str(spec["version"]).encode()}
    return pa.schema(fields, metadata=meta)


def version(name: str) -> int:
    return int(load_schema_file(name)["version"])


def check_table(table: pa.Table, expected: pa.Schema, where: str) -> None:
    """Raise ``SchemaError`` naming the first column that differs from ``expected``."""
    for f in expected:
        if f.name not in table.schema.names:
            raise SchemaError(f"{where}: column '{f.name}' is missing")
        got = table.schema.field(f.name).type
        if got != f.type:
            raise SchemaError(f"{where}: column '{f.name}' has type {got}, expected {f.type}")
