"""isapf: information-seeking artificial potential fields for a swarm over Eclipse Zenoh.

Kept import-light: an agent process imports only what it uses (numpy, no scipy/matplotlib).
The Python API (`isapf.run`, `isapf.sweep`, `isapf.load_runs`, `isapf.Run`, `isapf.Sweep`,
`isapf.RunError`: isapf/api.py) is imported on first use, never by `import isapf`.
"""

from typing import Any

__version__ = "0.1.0"

#: The package top's names that live in isapf/api.py, imported when first asked for.
_API = ("Run", "RunError", "Sweep", "load_runs", "run", "sweep")

__all__ = ["__version__", *_API]


def __getattr__(name: str) -> Any:
    if name in _API:
        import importlib

        if name == "sweep":  # the module isapf/sweep.py, callable as the API's sweep()
            return importlib.import_module("isapf.sweep")
        # by name: the package top sits on the ground floor, the API on the commands floor
        return getattr(importlib.import_module("isapf.api"), name)
    raise AttributeError(f"module 'isapf' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_API])
