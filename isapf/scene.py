"""The Foxglove 3-D scene of a run (`foxglove.SceneUpdate` on topic `scene`): its schema and
the scene built from truth, report and obs messages (the recording and `isapf view` both use
it)."""

from __future__ import annotations

import math
from typing import Any

from isapf.record_consts import DIALECT

# -- Foxglove SceneUpdate schema (inlined: no $ref) -----------------------------------------


def _fx_obj(title: str, props: dict[str, Any], required: list[str] | None = None) -> dict[str, Any]:
    return {
        "title": title,
        "type": "object",
        "properties": props,
        "required": list(props) if required is None else required,
    }


def _fx_num() -> dict[str, Any]:
    return {"type": "number"}


def _fx_time(title: str = "time") -> dict[str, Any]:
    return _fx_obj(
        title,
        {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
        },
    )


def _fx_vec3(title: str = "foxglove.Vector3") -> dict[str, Any]:
    return _fx_obj(title, {"x": _fx_num(), "y": _fx_num(), "z": _fx_num()})


def _fx_pose() -> dict[str, Any]:
    quat = _fx_obj(
        "foxglove.Quaternion", {"x": _fx_num(), "y": _fx_num(), "z": _fx_num(), "w": _fx_num()}
    )
    return _fx_obj("foxglove.Pose", {"position": _fx_vec3(), "orientation": quat})


def _fx_color() -> dict[str, Any]:
    return _fx_obj(
        "foxglove.Color", {"r": _fx_num(), "g": _fx_num(), "b": _fx_num(), "a": _fx_num()}
    )


def _fx_array(items: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": items}


def scene_update_schema() -> dict[str, Any]:
    """JSON Schema of `foxglove.SceneUpdate` (the primitives isapf uses, Foxglove's layout)."""
    prim = {
        "cubes": _fx_obj(
            "foxglove.CubePrimitive",
            {"pose": _fx_pose(), "size": _fx_vec3(), "color": _fx_color()},
        ),
        "spheres": _fx_obj(
            "foxglove.SpherePrimitive",
            {"pose": _fx_pose(), "size": _fx_vec3(), "color": _fx_color()},
        ),
        "cylinders": _fx_obj(
            "foxglove.CylinderPrimitive",
            {
                "pose": _fx_pose(),
                "size": _fx_vec3(),
                "bottom_scale": _fx_num(),
                "top_scale": _fx_num(),
                "color": _fx_color(),
            },
        ),
        "lines": _fx_obj(
            "foxglove.LinePrimitive",
            {
                "type": {
                    "enum": [0, 1, 2],
                    "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST",
                },
                "pose": _fx_pose(),
                "thickness": _fx_num(),
                "scale_invariant": {"type": "boolean"},
                "points": _fx_array(_fx_vec3("foxglove.Point3")),
                "color": _fx_color(),
                "colors": _fx_array(_fx_color()),
                "indices": _fx_array({"type": "integer", "minimum": 0}),
            },
        ),
        "texts": _fx_obj(
            "foxglove.TextPrimitive",
            {
                "pose": _fx_pose(),
                "billboard": {"type": "boolean"},
                "font_size": _fx_num(),
                "scale_invariant": {"type": "boolean"},
                "color": _fx_color(),
                "text": {"type": "string"},
            },
        ),
    }
    # Primitive kinds isapf never emits: always empty arrays (Foxglove requires the keys).
    empty = {"type": "array", "maxItems": 0}
    entity_props: dict[str, Any] = {
        "timestamp": _fx_time(),
        "frame_id": {"type": "string"},
        "id": {"type": "string"},
        "lifetime": _fx_obj(
            "duration",
            {"sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0}},
        ),
        "frame_locked": {"type": "boolean"},
        "metadata": _fx_array(
            _fx_obj(
                "foxglove.KeyValuePair", {"key": {"type": "string"}, "value": {"type": "string"}}
            )
        ),
        "arrows": empty,
        "cubes": _fx_array(prim["cubes"]),
        "spheres": _fx_array(prim["spheres"]),
        "cylinders": _fx_array(prim["cylinders"]),
        "lines": _fx_array(prim["lines"]),
        "triangles": empty,
        "texts": _fx_array(prim["texts"]),
        "models": empty,
    }
    deletion = _fx_obj(
        "foxglove.SceneEntityDeletion",
        {"timestamp": _fx_time(), "type": {"enum": [0, 1]}, "id": {"type": "string"}},
    )
    return {
        "$schema": DIALECT,
        "title": "foxglove.SceneUpdate",
        "description": "An update to the entities displayed in a 3D scene",
        "type": "object",
        "properties": {
            "deletions": _fx_array(deletion),
            "entities": _fx_array(_fx_obj("foxglove.SceneEntity", entity_props)),
        },
        "required": ["deletions", "entities"],
    }


#: Keys every SceneEntity must carry (Foxglove's schema requires them all).
ENTITY_KEYS = (
    "timestamp",
    "frame_id",
    "id",
    "lifetime",
    "frame_locked",
    "metadata",
    "arrows",
    "cubes",
    "spheres",
    "cylinders",
    "lines",
    "triangles",
    "texts",
    "models",
)


# -- Foxglove scene building ----------------------------------------------------------------

#: Matplotlib's tab10, so that Foxglove and the PNG plots colour agents alike.
PALETTE = (
    (0.122, 0.467, 0.706),
    (1.000, 0.498, 0.055),
    (0.173, 0.627, 0.173),
    (0.839, 0.153, 0.157),
    (0.580, 0.404, 0.741),
    (0.549, 0.337, 0.294),
    (0.890, 0.467, 0.761),
    (0.498, 0.498, 0.498),
    (0.737, 0.741, 0.133),
    (0.090, 0.745, 0.812),
)


def _color(rgb: tuple[float, float, float], a: float = 1.0) -> dict[str, float]:
    return {"r": rgb[0], "g": rgb[1], "b": rgb[2], "a": a}


def _r(v: float) -> float:
    """Scene coordinates rounded to 0.1 mm (the scene is for looking at; messages keep bits)."""
    return round(float(v), 4)


def _pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> dict[str, Any]:
    """A position and a rotation by `yaw` (rad) about z (a quaternion)."""
    return _pose_r(_r(x), _r(y), z, yaw)


def _pose_r(rx: float, ry: float, z: float = 0.0, yaw: float = 0.0) -> dict[str, Any]:
    """`_pose` of coordinates already rounded (`_r`): one rounding for several primitives."""
    return {
        "position": {"x": rx, "y": ry, "z": z},
        "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2.0), "w": math.cos(yaw / 2.0)},
    }


def ellipse_axes(cov: Any) -> tuple[float, float, float] | None:
    """The 1-sigma ellipse of a 2x2 covariance [xx, xy, yy]: semi-axes (major, minor) in m and
    the major axis's angle (rad); None if it is not a finite covariance."""
    try:
        xx, xy, yy = (float(c) for c in cov)
    except (TypeError, ValueError):
        return None
    if not all(math.isfinite(c) for c in (xx, xy, yy)) or xx < 0 or yy < 0:
        return None
    mid, half = 0.5 * (xx + yy), math.hypot(0.5 * (xx - yy), xy)
    l1, l2 = mid + half, max(mid - half, 0.0)
    return math.sqrt(l1), math.sqrt(l2), 0.5 * math.atan2(2.0 * xy, xx - yy)


def _stamp(ns: int) -> dict[str, int]:
    ns = max(int(ns), 0)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _entity(eid: str, ns: int, **prims: list[dict[str, Any]]) -> dict[str, Any]:
    e: dict[str, Any] = {
        "timestamp": _stamp(ns),
        "frame_id": "world",
        "id": eid,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": False,
        "metadata": [],
    }
    for k in ENTITY_KEYS[6:]:
        e[k] = prims.get(k, [])
    return e


def _text(
    x: float, y: float, text: str, rgb: tuple[float, float, float], size: float = 14.0
) -> dict[str, Any]:
    return _text_r(_r(x), _r(y), text, rgb, size)


def _text_r(
    rx: float, ry: float, text: str, rgb: tuple[float, float, float], size: float = 14.0
) -> dict[str, Any]:
    """`_text` at coordinates already rounded."""
    return {
        "pose": _pose_r(rx, ry, 0.6),
        "billboard": True,
        "font_size": size,
        "scale_invariant": True,
        "color": _color(rgb),
        "text": text,
    }


def waypoint_label(i: int) -> str:
    """A, B, C, ... Z, AA, AB ... (the paper's waypoint letters)."""
    s = ""
    i += 1
    while i:
        i, rem = divmod(i - 1, 26)
        s = chr(ord("A") + rem) + s
    return s


#: Link ends `Scene._link_point` keeps (a few steps' worth at 1,000 agents; then it starts
#: over). ~400 bytes each: 65,536 of them were 26 MB of a recorder's memory, filled within
#: its first two minutes at field-16 (every step's positions are new).
_POINTS_KEPT = 8192


class Scene:
    """Builds SceneUpdate messages from truth and report messages (state: paths so far)."""

    def __init__(self, scenario: dict[str, Any] | None, path_every: int, max_points: int):
        self.scenario = scenario or {}
        self.path_every = max(1, int(path_every))
        self.max_points = max(2, int(max_points))
        self.colors: dict[str, tuple[float, float, float]] = {}
        for a in self.scenario.get("agents", []) or []:
            self._agent_color(str(a.get("id")))
        #: each agent's path: every k-th true position (k doubles whenever the path would
        #: pass 2 x max_points, so a day's run keeps as many as a minute's), then the latest
        self.paths: dict[str, list[tuple[int, float, float]]] = {}
        #: per path: (positions seen, k, whether its last point is one of the k-th)
        self.path_state: dict[str, tuple[int, int, bool]] = {}
        #: each path (the list in `paths`) and its points as drawn (rounded once: `_path_points`)
        self._drawn: dict[str, tuple[list[Any], list[dict[str, float]]]] = {}
        self.last_refresh: int | None = None
        self._points: dict[tuple[float, float], dict[str, float]] = {}  # (_link_point)

    def _agent_color(self, aid: str) -> tuple[float, float, float]:
        if aid not in self.colors:
            self.colors[aid] = PALETTE[len(self.colors) % len(PALETTE)]
        return self.colors[aid]

    def static_entities(self, ns: int) -> list[dict[str, Any]]:
        """Anchors (cubes), waypoints (lettered spheres) and obstacles (cylinders)."""
        out = []
        grey = (0.35, 0.35, 0.35)
        anchors = self.scenario.get("anchors", []) or []
        if anchors:
            cubes, texts = [], []
            for a in anchors:
                x, y = a["pos"]
                cubes.append(
                    {"pose": _pose(x, y, 0.3), "size": {"x": 0.6, "y": 0.6, "z": 0.6}}
                    | {"color": _color(grey)}
                )
                texts.append(_text(x, y + 0.8, str(a["id"]), grey))
            out.append(_entity("anchors", ns, cubes=cubes, texts=texts))
        for a in self.scenario.get("agents", []) or []:
            rgb = self._agent_color(str(a["id"]))
            spheres, texts = [], []
            for i, (x, y) in enumerate(a.get("waypoints", [])):
                spheres.append(
                    {
                        "pose": _pose(x, y),
                        "size": {"x": 0.4, "y": 0.4, "z": 0.4},
                        "color": _color(rgb, 0.5),
                    }
                )
                texts.append(_text(x, y + 0.6, waypoint_label(i), rgb))
            out.append(_entity(f"waypoints/{a['id']}", ns, spheres=spheres, texts=texts))
        obstacles = self.scenario.get("obstacles", []) or []
        if obstacles:
            cyl = []
            for o in obstacles:
                x, y = o["pos"]
                d = 2.0 * float(o.get("radius", 0.0)) or 0.2
                cyl.append(
                    {
                        "pose": _pose(x, y, 0.25),
                        "size": {"x": d, "y": d, "z": 0.5},
                        "bottom_scale": 1.0,
                        "top_scale": 1.0,
                        "color": _color((0.2, 0.2, 0.2), 0.6),
                    }
                )
            out.append(_entity("obstacles", ns, cylinders=cyl))
        return out

    def _path_points(self, aid: str) -> list[dict[str, float]]:
        """The path's points, rounded as the scene draws them: each once, as it comes (a path
        is redrawn whole every `path_every` steps); rebuilt if `paths` was replaced."""
        pts = self.paths.get(aid, [])
        sample = self.path_state.get(aid, (0, 1, True))[2]
        m = len(pts) if sample else len(pts) - 1  # the kept points (a tail is replaced)
        of, drawn = self._drawn.get(aid, (None, []))
        if of is not pts or len(drawn) > m:
            drawn = []
            self._drawn[aid] = (pts, drawn)
        drawn.extend({"x": _r(x), "y": _r(y), "z": 0.0} for _, x, y in pts[len(drawn) : m])
        if sample:
            return drawn
        _, x, y = pts[-1]
        return [*drawn, {"x": _r(x), "y": _r(y), "z": 0.0}]

    def _extend_path(self, aid: str, path: list[tuple[int, float, float]], pt: Any) -> None:
        """Append the latest true position, keeping every k-th one and the last (bounded)."""
        n, k, sample = self.path_state.get(aid, (len(path), 1, True))
        if path and not sample:
            path.pop()  # the previous latest, not a k-th one
        path.append(pt)
        sample = n % k == 0
        n += 1
        if len(path) > 2 * self.max_points:  # keep every 2k-th: samples[j] is position j*k
            samples, tail = (path, None) if sample else (path[:-1], path[-1])
            if sample and (len(samples) - 1) % 2:
                tail = samples[-1]  # the latest stays, as the tail
            k *= 2
            sample = tail is None
            self.paths[aid] = samples[::2] + ([] if tail is None else [tail])
        self.path_state[aid] = (n, k, sample)

    def _path_entity(self, aid: str, ns: int) -> dict[str, Any]:
        pts = self._path_points(aid)
        stride = max(1, math.ceil(len(pts) / self.max_points))
        sel = pts[::stride]
        if pts and sel[-1] is not pts[-1]:
            sel.append(pts[-1])
        line = {
            "type": 0,
            "pose": _pose(0.0, 0.0),
            "thickness": 2.0,
            "scale_invariant": True,
            "points": sel,
            "color": _color(self._agent_color(aid), 0.9),
            "colors": [],
            "indices": [],
        }
        return _entity(f"agent/{aid}/path", ns, lines=[line])

    def update(self, kind: str, msg: dict[str, Any], ns: int) -> dict[str, Any] | None:
        """The SceneUpdate a truth, report or obs message makes (None: nothing to draw)."""
        fn = {"truth": self.from_truth, "report": self.from_report, "obs": self.from_obs}.get(kind)
        return None if fn is None else fn(msg, ns)

    def from_truth(self, msg: dict[str, Any], ns: int) -> dict[str, Any] | None:
        try:
            step = int(msg["step"])
            pairs = [(str(i), float(p[0]), float(p[1])) for i, p in zip(msg["ids"], msg["pos"])]
        except (KeyError, TypeError, ValueError, IndexError):
            return None
        ents = []
        refresh = self.last_refresh is None or step - self.last_refresh >= self.path_every
        if refresh:
            ents.extend(self.static_entities(ns))
        for aid, x, y in pairs:
            if not (math.isfinite(x) and math.isfinite(y)):
                continue
            rgb = self._agent_color(aid)
            path = self.paths.setdefault(aid, [])
            if not path or path[-1][0] < step:
                self._extend_path(aid, path, (step, x, y))
            rx, ry = _r(x), _r(y)
            sphere = {
                "pose": _pose_r(rx, ry, 0.25),
                "size": {"x": 0.5, "y": 0.5, "z": 0.5},
                "color": _color(rgb),
            }
            text = _text_r(rx, ry, aid, rgb)
            ents.append(_entity(f"agent/{aid}/truth", ns, spheres=[sphere], texts=[text]))
            if refresh:
                ents.append(self._path_entity(aid, ns))
        if refresh:
            self.last_refresh = step
        return {"deletions": [], "entities": ents}

    def from_obs(self, msg: dict[str, Any], ns: int) -> dict[str, Any] | None:
        """Radio links the channel let through to one agent this step (Eq. 1's links): a line
        from the agent's last true position to each transmitter's beaconed one."""
        try:
            aid = str(msg["id"])
            tx = [
                (str(lk["kind"]), float(lk["pos"][0]), float(lk["pos"][1])) for lk in msg["links"]
            ]
        except (KeyError, TypeError, ValueError, IndexError):
            return None
        path = self.paths.get(aid)
        tp = msg.get("true_pos")
        if path:
            x, y = path[-1][1], path[-1][2]
        elif isinstance(tp, list) and len(tp) == 2:
            x, y = float(tp[0]), float(tp[1])
        else:
            return None
        rgb = self._agent_color(aid)
        own = self._link_point(x, y)
        lines = []
        for kind, rgba in (("anchor", _color((0.5, 0.5, 0.5), 0.5)), ("agent", _color(rgb, 0.8))):
            pts = []
            for k, tx_x, tx_y in tx:
                if k == kind and math.isfinite(tx_x) and math.isfinite(tx_y):
                    pts += [own, self._link_point(tx_x, tx_y)]
            lines.append(
                {
                    "type": 2,  # LINE_LIST: one segment per link
                    "pose": _pose(0.0, 0.0),
                    "thickness": 1.0,
                    "scale_invariant": True,
                    "points": pts,
                    "color": rgba,
                    "colors": [],
                    "indices": [],
                }
            )
        return {"deletions": [], "entities": [_entity(f"agent/{aid}/links", ns, lines=lines)]}

    def _link_point(self, x: float, y: float) -> dict[str, float]:
        """A link's end in the scene, rounded once: an anchor is in every obs that hears it,
        an agent's beacon in each of its neighbours' (the same dict, the same JSON)."""
        pts = self._points
        pt = pts.get((x, y))
        if pt is None:
            if len(pts) >= _POINTS_KEPT:
                pts.clear()
            pt = pts[(x, y)] = {"x": _r(x), "y": _r(y), "z": 0.05}
        return pt

    def from_report(self, msg: dict[str, Any], ns: int) -> dict[str, Any] | None:
        try:
            aid = str(msg["id"])
            x, y = float(msg["est"][0]), float(msg["est"][1])
            var = float(msg.get("var", 0.0))
        except (KeyError, TypeError, ValueError, IndexError):
            return None
        if not (math.isfinite(x) and math.isfinite(y)):
            return None
        rgb = self._agent_color(aid)
        sd = math.sqrt(var) if math.isfinite(var) and var > 0 else 0.0
        # `--filter ekf` reports its covariance: its 1-sigma ellipse; else a disc of radius
        # sqrt(var), the RMS error (the estimate reports only the covariance's trace)
        ax = ellipse_axes(msg["track"].get("cov")) if isinstance(msg.get("track"), dict) else None
        a, b, yaw = (sd, sd, 0.0) if ax is None else ax
        dx, dy = (min(max(2.0 * r, 0.05), 50.0) for r in (a, b))  # diameters, visible, bounded
        rx, ry = _r(x), _r(y)
        spheres = [
            {
                "pose": _pose_r(rx, ry, 0.15),
                "size": {"x": 0.3, "y": 0.3, "z": 0.3},
                "color": _color(rgb, 0.6),
            },
            {  # a flat ellipse (or disc): the estimate's uncertainty
                "pose": _pose_r(rx, ry, 0.01, yaw),
                "size": {"x": dx, "y": dy, "z": 0.02},
                "color": _color(rgb, 0.2),
            },
        ]
        return {
            "deletions": [],
            "entities": [_entity(f"agent/{aid}/estimate", ns, spheres=spheres)],
        }
