"""A small TOML writer for the project's own tables (a scenario with changed parameters)."""

from __future__ import annotations

import json
import math
from typing import Any


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"TOML: cannot write {v!r}")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + "}"
    raise ValueError(f"TOML: cannot write a {type(v).__name__}")


def _key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else json.dumps(k)


def dumps(doc: dict[str, Any]) -> str:
    """TOML text of a dict: scalars and lists first, then tables, then arrays of tables."""
    lines: list[str] = []
    tables, arrays = {}, {}
    for k, v in doc.items():
        if isinstance(v, dict):
            tables[k] = v
        elif isinstance(v, list | tuple) and v and all(isinstance(x, dict) for x in v):
            arrays[k] = v
        elif isinstance(v, list | tuple) and not v:
            continue  # an empty array of tables: nothing to write
        else:
            lines.append(f"{_key(k)} = {_value(v)}")
    for k, t in tables.items():
        lines += ["", f"[{_key(k)}]", *(f"{_key(a)} = {_value(x)}" for a, x in t.items())]
    for k, items in arrays.items():
        for t in items:
            lines += ["", f"[[{_key(k)}]]", *(f"{_key(a)} = {_value(x)}" for a, x in t.items())]
    return "\n".join(lines) + "\n"
