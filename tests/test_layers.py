"""Imports only go down the floors of tests/layers.py, with no circle (docs/ARCHITECTURE.md)."""

from __future__ import annotations

import shutil
from pathlib import Path

import layers

ROOT = Path(__file__).resolve().parents[1]


def test_the_house_keeps_its_floors():
    assert layers.problems(ROOT) == []


def _copy(tmp: Path) -> Path:
    for pkg in layers.PACKAGES:
        shutil.copytree(ROOT / pkg, tmp / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    return tmp


def _add_line(path: Path, line: str) -> None:
    text = path.read_text()
    head, sep, rest = text.partition("from __future__ import annotations\n")
    path.write_text(head + sep + line + "\n" + rest)


def test_an_upward_import_is_found(tmp_path: Path):
    root = _copy(tmp_path)
    _add_line(root / "isapf" / "params.py", "from isapf.engine import simulate")
    found = layers.problems(root)
    assert any("isapf.params:" in p and "from a floor above" in p for p in found), found


def test_a_circle_is_found_even_on_one_floor_and_inside_a_function(tmp_path: Path):
    root = _copy(tmp_path)
    # rng and channel are both on the ground floor: only the circle is wrong
    _add_line(root / "isapf" / "rng.py", "def _f():\n    from isapf import channel\n")
    _add_line(root / "isapf" / "channel.py", "from isapf import rng")
    found = layers.problems(root)
    assert any(p.startswith("import circle:") and "isapf.rng" in p for p in found), found
    assert not any("from a floor above" in p for p in found), found


def test_one_role_may_not_import_another(tmp_path: Path):
    root = _copy(tmp_path)
    _add_line(root / "world" / "brain.py", "from agent.brain import Report")
    found = layers.problems(root)
    assert any("one role package from another" in p for p in found), found


def test_a_module_on_no_floor_is_named(tmp_path: Path):
    root = _copy(tmp_path)
    (root / "isapf" / "newthing.py").write_text('"""x"""\n')
    assert "isapf.newthing: on no floor" in "\n".join(layers.problems(root))
