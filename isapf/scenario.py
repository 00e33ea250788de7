"""Scenarios: anchors, agents with waypoints, obstacles and parameters, from TOML.

Built-in scenarios live in `isapf/scenarios/*.toml`; generated ones (`swarm-N`) come from a
function. Every error names the field it is about (e.g. ``agents[1].waypoints[0]``).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from isapf import rng
from isapf.errors import ScenarioError
from isapf.faults import parse_plan
from isapf.options import BY_NAME, TOML_KEYS, UsageError, check
from isapf.params import PARAM_NAMES, Params
from isapf.rng import entity_key

#: [params] keys that are run options, not Table I parameters (z_is is both: a Params field)
OPTION_KEYS = tuple(k for k in TOML_KEYS if k not in PARAM_NAMES)


@dataclass(frozen=True)
class AnchorSpec:
    id: str
    pos: tuple[float, float]


@dataclass(frozen=True)
class AgentSpec:
    id: str
    start: tuple[float, float]
    waypoints: tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class Obstacle:
    pos: tuple[float, float]
    radius: float


@dataclass(frozen=True)
class Scenario:
    """A mission: anchors and agents are kept sorted by id (the order of every array)."""

    name: str
    anchors: tuple[AnchorSpec, ...]
    agents: tuple[AgentSpec, ...]
    obstacles: tuple[Obstacle, ...] = ()
    params: Params = field(default_factory=Params)
    description: str = ""
    reconstruction: bool = False
    faults: tuple[dict[str, Any], ...] = ()
    source: str = ""
    #: the run options its [params] sets (isapf/options.py TOML_KEYS): their defaults for a
    #: run of this scenario (a flag or ISAPF_* variable still wins)
    options: tuple[tuple[str, Any], ...] = ()

    # -- arrays used by the engines ------------------------------------------------------
    @property
    def anchor_ids(self) -> list[str]:
        return [a.id for a in self.anchors]

    @property
    def agent_ids(self) -> list[str]:
        return [a.id for a in self.agents]

    def anchor_positions(self) -> np.ndarray:
        return np.array([a.pos for a in self.anchors], dtype=np.float64).reshape(-1, 2)

    def starts(self) -> np.ndarray:
        return np.array([a.start for a in self.agents], dtype=np.float64).reshape(-1, 2)

    def waypoints_padded(self) -> tuple[np.ndarray, np.ndarray]:
        """(Na, W, 2) waypoints padded with each agent's last one, and (Na,) counts."""
        w = max(len(a.waypoints) for a in self.agents)
        out = np.zeros((len(self.agents), w, 2))
        for i, a in enumerate(self.agents):
            wp = np.array(a.waypoints, dtype=np.float64)
            out[i, : len(wp)] = wp
            out[i, len(wp) :] = wp[-1]
        return out, np.array([len(a.waypoints) for a in self.agents], dtype=np.int64)

    def obstacle_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        c = np.array([o.pos for o in self.obstacles], dtype=np.float64).reshape(-1, 2)
        r = np.array([o.radius for o in self.obstacles], dtype=np.float64)
        return c, r

    def agent_keys(self) -> np.ndarray:
        return np.array([entity_key(i) for i in self.agent_ids], dtype=np.uint64)

    def anchor_keys(self) -> np.ndarray:
        return np.array([entity_key(i) for i in self.anchor_ids], dtype=np.uint64)

    def with_params(self, **kw: Any) -> Scenario:
        return replace(self, params=self.params.with_(**kw))

    def to_dict(self) -> dict[str, Any]:
        """The `isapf scenarios --json` form."""
        return {
            "name": self.name,
            "description": self.description,
            "reconstruction": self.reconstruction,
            "anchors": [{"id": a.id, "pos": list(a.pos)} for a in self.anchors],
            "agents": [
                {"id": a.id, "start": list(a.start), "waypoints": [list(w) for w in a.waypoints]}
                for a in self.agents
            ],
            "obstacles": [{"pos": list(o.pos), "radius": o.radius} for o in self.obstacles],
            "params": {**self.params.to_dict(), **dict(self.options)},
        }


# -- parsing and validation ------------------------------------------------------------------


def _err(where: str, field_name: str, msg: str) -> ScenarioError:
    return ScenarioError(f"{where}: {field_name}: {msg}")


def _point(v: Any, where: str, fname: str) -> tuple[float, float]:
    if not isinstance(v, list | tuple) or len(v) != 2:
        raise _err(where, fname, f"expected a point [x, y], got {v!r}")
    out = []
    for c in v:
        if isinstance(c, bool) or not isinstance(c, int | float):
            raise _err(where, fname, f"coordinates must be numbers, got {c!r}")
        if not math.isfinite(c):
            raise _err(where, fname, f"coordinates must be finite, got {c!r}")
        out.append(float(c))
    return out[0], out[1]


def _table(v: Any, where: str, fname: str, known: tuple[str, ...]) -> dict[str, Any]:
    """v as a table whose every key is in `known`."""
    if not isinstance(v, dict):
        raise _err(where, fname, "expected a table")
    for k in v:
        if k not in known:
            raise _err(where, f"{fname}.{k}", f"unknown field (known: {', '.join(known)})")
    return v


#: Names of the swarm's other processes: an agent or anchor by one of these names would be
#: confused with them in summary.json (`malformed_by_node`, `nodes`) and in the logs.
RESERVED_IDS = frozenset({"world", "router", "recorder", "launcher"})


def _ident(v: Any, where: str, fname: str) -> str:
    if not isinstance(v, str) or not v:
        raise _err(where, fname, f"expected a non-empty string id, got {v!r}")
    if not all(ch.isalnum() or ch in "-_" for ch in v):
        raise _err(where, fname, f"id {v!r} may hold only letters, digits, '-' and '_'")
    if v in RESERVED_IDS:
        raise _err(where, fname, f"id {v!r} is reserved: it names a process of the swarm")
    return v


_POSITIVE = {"d0", "n_p", "sigma_db", "sens_range", "eta_thres", "goal_thres", "mu", "max_steps"}
_NONNEG = {"z_a", "z_r", "z_is", "sigma_tr"}


def parse_params(raw: Any, where: str) -> Params:
    """Table I's parameters of a [params] table (see `parse_options` for the rest)."""
    if raw is None:
        return Params()
    if not isinstance(raw, dict):
        raise _err(where, "params", "expected a table")
    kw: dict[str, Any] = {}
    for k, v in raw.items():
        fname = f"params.{k}"
        if k in OPTION_KEYS:
            continue
        if k not in PARAM_NAMES:
            known = ", ".join((*PARAM_NAMES, *OPTION_KEYS))
            raise _err(where, fname, f"unknown parameter (known: {known})")
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise _err(where, fname, f"expected a finite number, got {v!r}")
        if k == "max_steps":
            if int(v) != v:
                raise _err(where, fname, f"expected a whole number, got {v!r}")
            v = int(v)
        if k in _POSITIVE and v <= 0:
            raise _err(where, fname, f"must be > 0, got {v!r}")
        if k in _NONNEG and v < 0:
            raise _err(where, fname, f"must be >= 0, got {v!r}")
        if k in BY_NAME:  # z_is: also a run option, with the option's range
            try:
                check(BY_NAME[k], v, f"{where}: {fname}")
            except UsageError as e:
                raise ScenarioError(str(e)) from None
        kw[k] = float(v) if k != "max_steps" else v
    return Params(**kw)


def parse_options(raw: Any, where: str) -> tuple[tuple[str, Any], ...]:
    """The run options a [params] table sets (the table's TOML keys), each validated."""
    if not isinstance(raw, dict):
        return ()
    out = []
    for k, v in raw.items():
        if k in OPTION_KEYS:
            try:
                out.append((k, check(BY_NAME[k], v, f"{where}: params.{k}")))
            except UsageError as e:
                raise ScenarioError(str(e)) from None
    return tuple(out)


def from_dict(raw: dict[str, Any], where: str = "<scenario>") -> Scenario:
    """Validate a parsed scenario table; errors name the field."""
    if not isinstance(raw, dict):
        raise _err(where, "(top level)", "expected a table")
    known = {
        "name",
        "description",
        "reconstruction",
        "anchors",
        "agents",
        "obstacles",
        "params",
        "faults",
    }
    for k in raw:
        if k not in known:
            raise _err(where, k, f"unknown field (known: {', '.join(sorted(known))})")
    name = raw.get("name")
    if not isinstance(name, str) or not name:
        raise _err(where, "name", f"expected a non-empty string, got {name!r}")
    desc = raw.get("description", "")
    if not isinstance(desc, str):
        raise _err(where, "description", "expected a string")
    recon = raw.get("reconstruction", False)
    if not isinstance(recon, bool):
        raise _err(where, "reconstruction", "expected true or false")

    anchors_raw = raw.get("anchors")
    if not isinstance(anchors_raw, list) or not anchors_raw:
        raise _err(where, "anchors", "expected a non-empty array of tables [[anchors]]")
    anchors = []
    seen: dict[str, str] = {}
    for i, a in enumerate(anchors_raw):
        f = f"anchors[{i}]"
        a = _table(a, where, f, ("id", "pos"))
        aid = _ident(a.get("id"), where, f"{f}.id")
        if aid in seen:
            raise _err(where, f"{f}.id", f"duplicate id {aid!r} (also {seen[aid]})")
        seen[aid] = f
        anchors.append(AnchorSpec(aid, _point(a.get("pos"), where, f"{f}.pos")))

    agents_raw = raw.get("agents")
    if not isinstance(agents_raw, list) or not agents_raw:
        raise _err(where, "agents", "expected a non-empty array of tables [[agents]]")
    agents = []
    for i, a in enumerate(agents_raw):
        f = f"agents[{i}]"
        a = _table(a, where, f, ("id", "start", "waypoints"))
        gid = _ident(a.get("id"), where, f"{f}.id")
        if gid in seen:
            raise _err(where, f"{f}.id", f"duplicate id {gid!r} (also {seen[gid]})")
        seen[gid] = f
        start = _point(a.get("start"), where, f"{f}.start")
        wps = a.get("waypoints")
        if not isinstance(wps, list) or not wps:
            raise _err(where, f"{f}.waypoints", "expected a non-empty array of points")
        agents.append(
            AgentSpec(
                gid,
                start,
                tuple(_point(w, where, f"{f}.waypoints[{j}]") for j, w in enumerate(wps)),
            )
        )

    if not isinstance(raw.get("obstacles", []), list):
        raise _err(where, "obstacles", "expected an array of tables [[obstacles]]")
    obstacles = []
    for i, o in enumerate(raw.get("obstacles", [])):
        f = f"obstacles[{i}]"
        o = _table(o, where, f, ("pos", "radius"))
        r = o.get("radius", 0.0)
        if isinstance(r, bool) or not isinstance(r, int | float) or not (0 <= r < 1e6):
            raise _err(where, f"{f}.radius", f"expected a number >= 0, got {r!r}")
        obstacles.append(Obstacle(_point(o.get("pos"), where, f"{f}.pos"), float(r)))

    params = parse_params(raw.get("params"), where)
    opts = parse_options(raw.get("params"), where)
    faults_raw = raw.get("faults", [])
    if not isinstance(faults_raw, list) or not all(isinstance(x, dict) for x in faults_raw):
        raise _err(where, "faults", "expected an array of tables [[faults]]")
    scen = Scenario(
        name=name,
        anchors=tuple(sorted(anchors, key=lambda a: a.id)),
        agents=tuple(sorted(agents, key=lambda a: a.id)),
        obstacles=tuple(obstacles),
        params=params,
        description=desc,
        reconstruction=recon,
        faults=tuple(faults_raw),
        source=where,
        options=opts,
    )
    if scen.faults:
        parse_plan(list(scen.faults), scen, where=where, prefix="faults")
    return scen


def load_file(path: str | Path) -> Scenario:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ScenarioError(f"{p}: cannot read: {e.strerror or e}") from e
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{p}: not valid TOML: {e}") from e
    return from_dict(raw, where=str(p))


# -- registry ----------------------------------------------------------------------------------


def _builtin_files() -> dict[str, Any]:
    root = resources.files("isapf") / "scenarios"
    return {p.name[:-5]: p for p in root.iterdir() if p.name.endswith(".toml")}


def swarm(n: int) -> Scenario:
    """A generated scenario for scaling studies: n agents start on a circle of radius 20 m and
    cross to the antipodal point, with 8 anchors around and 1 at the centre."""
    if n < 1 or n > 512:
        raise ScenarioError(f"swarm-{n}: agents: expected 1..512 agents")
    R = 20.0
    anchors = [
        AnchorSpec(f"anchor{i:02d}", (round(26.0 * math.cos(a), 6), round(26.0 * math.sin(a), 6)))
        for i, a in enumerate(np.linspace(0, 2 * math.pi, 8, endpoint=False) + math.pi / 8)
    ]
    anchors.append(AnchorSpec("anchor08", (0.0, 0.0)))
    agents = []
    for i in range(n):
        a = 2 * math.pi * i / n
        start = (round(R * math.cos(a), 6), round(R * math.sin(a), 6))
        goal = (-start[0], -start[1])
        agents.append(AgentSpec(f"agent{i:03d}", start, (goal,)))
    return Scenario(
        name=f"swarm-{n}",
        anchors=tuple(anchors),
        agents=tuple(agents),
        params=Params(max_steps=600),
        options=(("neighbours", SWARM_NEIGHBOURS),),
        description=f"Generated: {n} agents crossing a 40 m circle, 9 anchors, local networks"
        f" of at most {SWARM_NEIGHBOURS} neighbours (the dense stress test)",
        reconstruction=False,
        source=f"generated:swarm-{n}",
    )


#: K of swarm-N: every agent hears every other, each uses its 8 nearest.
SWARM_NEIGHBOURS = 8
#: field-N: each agent owns a square cell of this side (m), anchors sit on every other cell
#: corner (a lattice of twice this spacing), K = FIELD_NEIGHBOURS.
FIELD_CELL = 15.0
FIELD_NEIGHBOURS = 4
FIELD_MAX = 10_000


def field_n(n: int) -> Scenario:
    """A generated swarm of constant density: n agents, one per 15 m cell of a near-square
    grid (the area grows with n), anchors on a 30 m lattice covering it, each agent a short
    tour (three corners of a 6-8 m square around its cell's centre, from the fourth).

    Tours stay inside their cells: no point that every agent must cross, no two agents
    within eta_thres of each other, every waypoint more than eta_thres from every anchor.
    The corner to start from, the direction and the square's size are keyed by the agent id.
    """
    if n < 1 or n > FIELD_MAX:
        raise ScenarioError(f"field-{n}: agents: expected 1..{FIELD_MAX} agents")
    g = FIELD_CELL
    cols = math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols)
    spacing = 2.0 * g
    ax = math.ceil(cols * g / spacing)
    ay = math.ceil(rows * g / spacing)
    anchors = [
        AnchorSpec(f"anchor{i * (ay + 1) + j:05d}", (i * spacing, j * spacing))
        for i in range(ax + 1)
        for j in range(ay + 1)
    ]
    ids = [f"agent{i:05d}" for i in range(n)]
    keys = np.array([entity_key(a) for a in ids], dtype=np.uint64)
    u = rng.uniform(0, rng.SCENARIO, keys[:, None], np.arange(3)[None, :])
    corners = ((-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0))
    agents = []
    for i, aid in enumerate(ids):
        c, r = i % cols, i // cols
        cx, cy = (c + 0.5) * g, (r + 0.5) * g
        h = 3.0 + float(u[i, 0])  # half side in [3, 4] m
        first = int(u[i, 1] * 4)
        turn = 1 if u[i, 2] < 0.5 else -1
        pts = [
            (
                round(cx + h * corners[(first + turn * k) % 4][0], 6),
                round(cy + h * corners[(first + turn * k) % 4][1], 6),
            )
            for k in range(4)
        ]
        agents.append(AgentSpec(aid, pts[0], tuple(pts[1:])))
    return Scenario(
        name=f"field-{n}",
        anchors=tuple(anchors),
        agents=tuple(agents),
        params=Params(max_steps=600),
        options=(("neighbours", FIELD_NEIGHBOURS),),
        description=f"Generated: {n} agents at constant density (one per {g:g} m cell,"
        f" {cols}x{rows} cells), {len(anchors)} anchors on a {spacing:g} m lattice,"
        f" local networks of at most {FIELD_NEIGHBOURS} neighbours",
        reconstruction=False,
        source=f"generated:field-{n}",
    )


#: Named scenario factories besides the TOML files: prefix -> factory(suffix).
GENERATORS: dict[str, Callable[[str], Scenario]] = {
    "swarm-": lambda suffix: swarm(int(suffix)),
    "field-": lambda suffix: field_n(int(suffix)),
}


def names() -> list[str]:
    """Names `isapf scenarios` lists (each generated family is listed by one example)."""
    return [*sorted(_builtin_files()), "field-16", "swarm-8"]


def load(name_or_path: str) -> Scenario:
    """A built-in scenario by name, a generated one (`swarm-N`), or a TOML file by path."""
    files = _builtin_files()
    if name_or_path in files:
        raw = tomllib.loads(files[name_or_path].read_text())
        return from_dict(raw, where=f"builtin:{name_or_path}")
    for prefix, make in GENERATORS.items():
        if name_or_path.startswith(prefix) and name_or_path[len(prefix) :].isdigit():
            return make(name_or_path[len(prefix) :])
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return load_file(p)
    raise ScenarioError(
        f"{name_or_path}: unknown scenario (built-in: {', '.join(names())}; or a .toml path)"
    )
