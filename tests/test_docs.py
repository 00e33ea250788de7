"""The code and docs cite only what the repository holds: every "errata N" a section of
docs/ERRATA.md, every test docs/ERRATA.md names a test that exists, every .md file a file
of the repository, and nothing outside it (the project brief is not part of the product)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ERRATA = ROOT / "docs/ERRATA.md"
SOURCES = (
    "isapf",
    "agent",
    "anchor",
    "world",
    "tests",
    "benchmarks",
    "scripts",
    "docs",
    "examples",
    "containers",
)


def _files() -> list[Path]:
    out = [p for p in ROOT.glob("*.md")]
    for d in SOURCES:
        out += [p for p in (ROOT / d).rglob("*") if p.suffix in (".py", ".md", ".toml")]
    return [p for p in out if ".venv" not in p.parts]


def _sections() -> set[int]:
    return {int(m) for m in re.findall(r"^## (\d+)\. ", ERRATA.read_text(), re.M)}


#: "errata 5", "ERRATA 5", "errata-6", "errata6", "Errata 4", "errata 3-5", "errata 2 and 9",
#: "errata 1, 2, 3"
CITE = re.compile(r"\berrata[ -]?(\d+(?:\s*(?:-|,|and)\s*\d+)*)", re.I)


def test_every_errata_citation_names_a_section():
    have = _sections()
    assert have == set(range(1, 10)), have
    bad = []
    for p in _files():
        for m in CITE.finditer(p.read_text(errors="replace")):
            nums = [int(n) for n in re.findall(r"\d+", m.group(1))]
            if "-" in m.group(1):
                lo, hi = nums[0], nums[-1]
                nums = list(range(lo, hi + 1))
            bad += [f"{p.relative_to(ROOT)}: {m.group(0)!r}" for n in nums if n not in have]
    assert not bad, bad


def test_the_tests_errata_names_exist():
    text = ERRATA.read_text()
    missing = []
    current: Path | None = None
    for m in re.finditer(r"`(tests/[\w/]+\.py)(?:::(\w+))?`|`(test_\w+)`", text):
        if m.group(1):
            current = ROOT / m.group(1)
            assert current.is_file(), m.group(1)
        name = m.group(2) or m.group(3)
        if name is None:
            continue
        assert current is not None, f"{name}: no test file named before it"
        if not re.search(rf"^def {name}\(", current.read_text(), re.M):
            missing.append(f"{current.name}::{name}")
    assert not missing, missing


#: Files cited by work in progress, to be written by the issue named (remove when landed).
PROMISED: dict[str, str] = {}


def test_cited_md_files_exist_and_nothing_outside_is_cited():
    bad = []
    for p in _files():
        text = p.read_text(errors="replace")
        rel = p.relative_to(ROOT)
        for m in re.finditer(r"(?<![\w/.-])((?:\.\./)*(?:[\w-]+/)*[A-Z][\w-]*\.md)\b", text):
            name = m.group(1)
            near = (p.parent / name).resolve()
            if "shared/" in name or (name.startswith("../") and ROOT not in near.parents):
                bad.append(f"{rel}: cites {name} (outside the repository)")
            elif name in PROMISED:
                continue
            elif not ((ROOT / name).is_file() or near.is_file()):
                bad.append(f"{rel}: cites {name}, which is not in the repository")
        if re.search(r"\bDESIGN\.md|\.\./shared\b|\bshared/paper\b", text) and p != Path(__file__):
            bad.append(f"{rel}: cites the project brief")
    assert not bad, bad


def test_the_readme_protocol_table_names_every_field_of_the_protocol():
    """Every message type of `protocol.SPECS` has a row in README.md's protocol table, and
    the row names each of its fields (the table cannot drift from the wire format)."""
    from isapf.protocol import SPECS

    rows: dict[str, str] = {}
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    for line in readme.splitlines():
        m = re.match(r"^\| `[^`]+` \| (\w+) \| [^|]+ \| (.*) \|$", line.strip())
        if m:
            rows[m.group(1)] = rows.get(m.group(1), "") + m.group(2)
    missing = [
        f"{t}.{f}" if t in rows else t
        for t, (spec, _) in SPECS.items()
        for f in (spec if t in rows else [""])
        if t not in rows or f"`{f}`" not in rows[t]
    ]
    assert missing == [], f"README.md's protocol table lacks: {sorted(set(missing))}"


def test_the_readme_protocol_table_is_the_generated_one():
    """README.md's protocol table is `protocol.markdown_table()` (from protocol.MESSAGES), as
    `python -m isapf.protocol --markdown` prints it: one source for wire format and docs."""
    from isapf import protocol

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    m = re.search(
        r"<!-- protocol table: generated [^\n]*-->\n(.*?)<!-- end of protocol table -->",
        readme,
        re.S,
    )
    assert m, "README.md lacks the generated protocol table's markers"
    assert m.group(1) == protocol.markdown_table(), (
        "regenerate: python -m isapf.protocol --markdown"
    )
    out = subprocess.run(
        [sys.executable, "-m", "isapf.protocol", "--markdown"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert out == protocol.markdown_table()
