"""The JSON Schema of ``analyze --json`` output and a small validator (no dependency).

The validator covers the keywords ``analysis.schema.json`` uses: ``$ref`` (local), ``type``,
``required``, ``properties``, ``additionalProperties``, ``items``, ``minItems``, ``enum``,
``minimum``, ``minLength``, ``pattern`` (``re.search``, as JSON Schema); other keywords are
ignored.

Example:
    >>> validate({"model": "x"}, {"type": "object", "required": ["model", "backends"]})
    ["$: missing required property 'backends'"]
"""

from __future__ import annotations

import json
import re
from functools import cache
from importlib import resources
from typing import Any

SCHEMA_FILE = "analysis.schema.json"

_TYPES: dict[str, tuple[type, ...]] = {
    "object": (dict,),
    "array": (list, tuple),
    "string": (str,),
    "integer": (int,),
    "number": (int, float),
    "boolean": (bool,),
    "null": (type(None),),
}


@cache
def load_schema() -> dict[str, Any]:
    """The bundled ``analysis.schema.json``.

    >>> load_schema()["$ref"]
    '#/$defs/analysis'
    """
    text = resources.files(__package__).joinpath(SCHEMA_FILE).read_text(encoding="utf-8")
    return json.loads(text)


def _is_type(value: Any, name: str) -> bool:
    if name in ("integer", "number") and isinstance(value, bool):
        return False  # JSON booleans are not numbers
    return isinstance(value, _TYPES[name])


def _resolve(ref: str, root: dict[str, Any]) -> dict[str, Any]:
    if not ref.startswith("#/"):
        raise ValueError(f"$ref {ref!r}: only local references ('#/...') are supported")
    node: Any = root
    for part in ref[2:].split("/"):
        node = node[part]
    return node


def validate(doc: Any, schema: dict[str, Any] | None = None) -> list[str]:
    """Errors of ``doc`` against ``schema`` (default: the bundled one); ``[]`` when valid.

    >>> validate({"a": 1}, {"properties": {"a": {"type": "string"}}})
    ['$.a: expected type string, got int']
    """
    root = load_schema() if schema is None else schema
    errors: list[str] = []
    _check(doc, root, root, "$", errors)
    return errors


def _check(
    value: Any, schema: dict[str, Any], root: dict[str, Any], where: str, errors: list[str]
) -> None:
    if "$ref" in schema:
        _check(value, _resolve(schema["$ref"], root), root, where, errors)
    if "type" in schema:
        names = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        if not any(_is_type(value, n) for n in names):
            errors.append(f"{where}: expected type {'|'.join(names)}, got {type(value).__name__}")
            return
    if "enum" in schema and value not in schema["enum"]:
        errors.append(f"{where}: expected one of {schema['enum']}, got {value!r}")
    if "minimum" in schema and _is_type(value, "number") and value < schema["minimum"]:
        errors.append(f"{where}: expected >= {schema['minimum']}, got {value}")
    if "minLength" in schema and isinstance(value, str) and len(value) < schema["minLength"]:
        errors.append(f"{where}: expected a string of length >= {schema['minLength']}")
    if "pattern" in schema and isinstance(value, str) and not re.search(schema["pattern"], value):
        errors.append(f"{where}: expected a string matching {schema['pattern']!r}, got {value!r}")
    if isinstance(value, (list, tuple)):
        if "minItems" in schema and len(value) < schema["minItems"]:
            errors.append(f"{where}: expected at least {schema['minItems']} items")
        if "items" in schema:
            for i, item in enumerate(value):
                _check(item, schema["items"], root, f"{where}[{i}]", errors)
    if isinstance(value, dict):
        for key in schema.get("required", []):
            if key not in value:
                errors.append(f"{where}: missing required property {key!r}")
        props = schema.get("properties", {})
        extra = schema.get("additionalProperties", True)
        for key, item in value.items():
            if key in props:
                _check(item, props[key], root, f"{where}.{key}", errors)
            elif extra is False:
                errors.append(f"{where}: unexpected property {key!r}")
            elif isinstance(extra, dict):
                _check(item, extra, root, f"{where}.{key}", errors)


def check(doc: Any) -> Any:
    """``doc`` when it validates against the bundled schema, else ``ValueError`` listing errors.

    >>> check([])
    Traceback (most recent call last):
    ...
    ValueError: analysis JSON does not match analysis.schema.json: $: expected type object, got list
    """
    errors = validate(doc)
    if errors:
        raise ValueError(f"analysis JSON does not match {SCHEMA_FILE}: " + "; ".join(errors[:10]))
    return doc


__all__ = ["SCHEMA_FILE", "check", "load_schema", "validate"]
