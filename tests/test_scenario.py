"""Scenarios: the registry, the built-in TOML files, and validation errors that name the field.

(The reconstruction claims of ERRATA 7 -- CRB maximum at waypoint A and so on -- are tested
elsewhere.)
"""

from __future__ import annotations

import numpy as np
import pytest

from isapf import scenario
from isapf.params import Params
from isapf.scenario import ScenarioError

GOOD = """\
name = "mini"
description = "a test scenario"

[params]
sens_range = 25
z_is = 0.4

[[anchors]]
id = "B2"
pos = [10.0, 0.0]

[[anchors]]
id = "B1"
pos = [0.0, 0.0]

[[anchors]]
id = "B3"
pos = [5.0, 9.0]

[[agents]]
id = "zeta"
start = [2.0, 2.0]
waypoints = [[8.0, 3.0], [4.0, 6.0]]

[[agents]]
id = "alpha"
start = [6, 1]
waypoints = [[1.0, 5.0]]

[[obstacles]]
pos = [5.0, 4.0]
radius = 0.5
"""


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


# -- registry and built-ins ----------------------------------------------------------------


def test_registry_lists_the_paper_scenarios_and_swarm():
    names = scenario.names()
    assert "noncollaborative" in names and "collaborative" in names
    assert "swarm-8" in names
    s = scenario.load("swarm-8")
    assert s.name == "swarm-8" and len(s.agents) == 8 and len(s.anchors) == 9
    assert not s.reconstruction
    # a swarm agent crosses to the antipodal point
    for a in s.agents:
        np.testing.assert_allclose(a.waypoints[-1], -np.array(a.start), atol=1e-9)
    assert len(scenario.load("swarm-3").agents) == 3


@pytest.mark.parametrize("bad", ["swarm-0", "swarm-513"])
def test_swarm_size_is_checked(bad):
    with pytest.raises(ScenarioError, match="agents"):
        scenario.load(bad)


def test_unknown_scenario_name():
    with pytest.raises(ScenarioError, match="unknown scenario"):
        scenario.load("no-such-scenario")


@pytest.mark.parametrize(
    ("name", "n_agents", "n_anchors"), [("noncollaborative", 1, 3), ("collaborative", 2, 5)]
)
def test_builtin_scenarios_load_as_reconstructions(name, n_agents, n_anchors):
    s = scenario.load(name)
    assert s.name == name
    assert s.reconstruction is True
    assert "RECONSTRUCTION" in s.description
    assert len(s.agents) == n_agents and len(s.anchors) == n_anchors
    assert s.params == Params(max_steps=s.params.max_steps)  # Table I otherwise
    assert s.source == f"builtin:{name}"
    # the arrays the engines use are sorted by id and consistent
    assert s.agent_ids == sorted(s.agent_ids) and s.anchor_ids == sorted(s.anchor_ids)
    assert s.anchor_positions().shape == (n_anchors, 2)
    assert s.starts().shape == (n_agents, 2)
    assert len(set(s.agent_keys().tolist())) == n_agents
    assert len(set(s.anchor_keys().tolist())) == n_anchors
    wps, n_wp = s.waypoints_padded()
    assert wps.shape[0] == n_agents and list(n_wp) == [len(a.waypoints) for a in s.agents]


def test_paper_anchor_counts_match_section_iv():
    # "three anchor nodes" (non-collaborative), "two mobile agents ... five anchors"
    assert len(scenario.load("noncollaborative").anchors) == 3
    assert len(scenario.load("noncollaborative").agents[0].waypoints) == 3  # A, B, C
    c = scenario.load("collaborative")
    assert len(c.anchors) == 5 and len(c.agents) == 2


def test_good_file_loads_sorted_with_params(tmp_path):
    p = write(tmp_path, GOOD)
    s = scenario.load_file(p)
    assert s.name == "mini" and s.description == "a test scenario"
    assert s.reconstruction is False
    assert s.anchor_ids == ["B1", "B2", "B3"]
    assert s.agent_ids == ["alpha", "zeta"]
    np.testing.assert_array_equal(s.starts(), [[6.0, 1.0], [2.0, 2.0]])
    assert isinstance(s.agents[0].start[0], float)
    assert s.params.sens_range == 25.0 and isinstance(s.params.sens_range, float)
    assert s.params.z_is == 0.4 and s.params.P0 == Params().P0
    c, r = s.obstacle_arrays()
    np.testing.assert_array_equal(c, [[5.0, 4.0]])
    np.testing.assert_array_equal(r, [0.5])
    wps, n_wp = s.waypoints_padded()
    assert wps.shape == (2, 2, 2)
    np.testing.assert_array_equal(wps[0], [[1.0, 5.0], [1.0, 5.0]])  # padded with the last
    np.testing.assert_array_equal(n_wp, [1, 2])
    assert str(p) in s.source
    # load() accepts a path too, and the dict form round-trips
    assert scenario.load(str(p)) == s
    again = scenario.from_dict(s.to_dict())
    assert again.anchors == s.anchors and again.agents == s.agents
    assert again.obstacles == s.obstacles and again.params == s.params


def test_with_params():
    s = scenario.load("noncollaborative").with_params(z_is=0.7, max_steps=10)
    assert s.params.z_is == 0.7 and s.params.max_steps == 10
    assert scenario.load("noncollaborative").params.z_is == 0.0


# -- bad files: a ScenarioError that names the field ---------------------------------------


def _replace(old, new, count=1):
    assert old in GOOD, old
    return GOOD.replace(old, new, count)


BAD = {
    "missing anchors": (
        "\n".join(
            line
            for line in GOOD.split("[[agents]]", 1)[0].splitlines()
            if "anchors" not in line and "pos" not in line and 'id = "B' not in line
        )
        + "\n[[agents]]"
        + GOOD.split("[[agents]]", 1)[1],
        "anchors",
    ),
    "anchors not tables": (
        'name = "mini"\nanchors = [1, 2]\n[[agents]]' + GOOD.split("[[agents]]", 1)[1],
        "anchors[0]",
    ),
    "point with one coordinate": (_replace("pos = [10.0, 0.0]", "pos = [10.0]"), "anchors[0].pos"),
    "point with three coordinates": (
        _replace("pos = [10.0, 0.0]", "pos = [10.0, 0.0, 1.0]"),
        "anchors[0].pos",
    ),
    "point not an array": (_replace("pos = [0.0, 0.0]", 'pos = "origin"'), "anchors[1].pos"),
    "string coordinate": (_replace("start = [2.0, 2.0]", 'start = [2.0, "2"]'), "agents[0].start"),
    "boolean coordinate": (_replace("pos = [5.0, 9.0]", "pos = [5.0, true]"), "anchors[2].pos"),
    "nan coordinate": (_replace("pos = [5.0, 9.0]", "pos = [nan, 9.0]"), "anchors[2].pos"),
    "inf coordinate": (_replace("start = [6, 1]", "start = [6, inf]"), "agents[1].start"),
    "missing start": (_replace("start = [6, 1]\n", ""), "agents[1].start"),
    "missing anchor pos": (_replace("pos = [0.0, 0.0]\n", ""), "anchors[1].pos"),
    "bad waypoint": (
        _replace("waypoints = [[8.0, 3.0], [4.0, 6.0]]", "waypoints = [[8.0, 3.0], [4.0]]"),
        "agents[0].waypoints[1]",
    ),
    "empty waypoints": (
        _replace("waypoints = [[1.0, 5.0]]", "waypoints = []"),
        "agents[1].waypoints",
    ),
    "missing waypoints": (_replace("waypoints = [[1.0, 5.0]]\n", ""), "agents[1].waypoints"),
    "duplicate anchor id": (_replace('id = "B1"', 'id = "B2"'), "anchors[1].id"),
    "duplicate agent id": (_replace('id = "alpha"', 'id = "zeta"'), "agents[1].id"),
    "agent id equals anchor id": (_replace('id = "alpha"', 'id = "B3"'), "agents[1].id"),
    "bad id characters": (_replace('id = "B1"', 'id = "B 1"'), "anchors[1].id"),
    "empty id": (_replace('id = "zeta"', 'id = ""'), "agents[0].id"),
    "reserved agent id": (_replace('id = "zeta"', 'id = "world"'), "agents[0].id"),
    "reserved anchor id": (_replace('id = "B1"', 'id = "recorder"'), "anchors[1].id"),
    "numeric id": (_replace('id = "zeta"', "id = 7"), "agents[0].id"),
    "unknown anchor field": (
        _replace("pos = [10.0, 0.0]", "pos = [10.0, 0.0]\nheight = 2"),
        "anchors[0].height",
    ),
    "unknown agent field": (
        _replace("start = [6, 1]", "start = [6, 1]\nspeed = 2"),
        "agents[1].speed",
    ),
    "unknown param": (_replace("z_is = 0.4", "z_is = 0.4\ngamma = 400"), "params.gamma"),
    "negative sens_range": (_replace("sens_range = 25", "sens_range = -25"), "params.sens_range"),
    "zero sens_range": (_replace("sens_range = 25", "sens_range = 0"), "params.sens_range"),
    "negative z_is": (_replace("z_is = 0.4", "z_is = -0.1"), "params.z_is"),
    "non-number param": (_replace("z_is = 0.4", 'z_is = "high"'), "params.z_is"),
    "boolean param": (_replace("z_is = 0.4", "z_is = true"), "params.z_is"),
    "infinite param": (_replace("z_is = 0.4", "mu = inf"), "params.mu"),
    "fractional max_steps": (_replace("z_is = 0.4", "max_steps = 10.5"), "params.max_steps"),
    "zero max_steps": (_replace("z_is = 0.4", "max_steps = 0"), "params.max_steps"),
    "negative sigma_db": (_replace("z_is = 0.4", "sigma_db = -0.5"), "params.sigma_db"),
    "params not a table": (
        _replace("[params]\nsens_range = 25\nz_is = 0.4\n", "params = 3\n"),
        "params",
    ),
    "unknown top-level key": (_replace('name = "mini"', 'name = "mini"\ncolour = "red"'), "colour"),
    "missing name": (_replace('name = "mini"\n', ""), "name"),
    "empty name": (_replace('name = "mini"', 'name = ""'), "name"),
    "description not a string": (
        _replace('description = "a test scenario"', "description = 3"),
        "description",
    ),
    "reconstruction not a boolean": (
        _replace('name = "mini"', 'name = "mini"\nreconstruction = "yes"'),
        "reconstruction",
    ),
    "negative obstacle radius": (_replace("radius = 0.5", "radius = -0.5"), "obstacles[0].radius"),
    "obstacle radius not a number": (
        _replace("radius = 0.5", 'radius = "big"'),
        "obstacles[0].radius",
    ),
    "obstacle without pos": (_replace("pos = [5.0, 4.0]\n", ""), "obstacles[0].pos"),
    "unknown obstacle field": (
        _replace("radius = 0.5", "radius = 0.5\nshape = 1"),
        "obstacles[0].shape",
    ),
    "no agents": (GOOD.split("[[agents]]", 1)[0], "agents"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_file_names_the_field(tmp_path, case):
    text, field = BAD[case]
    p = write(tmp_path, text)
    with pytest.raises(ScenarioError) as ei:
        scenario.load_file(p)
    msg = str(ei.value)
    assert str(p) in msg  # the file
    if field is not None:
        assert f": {field}: " in msg, msg


def test_bad_toml_syntax(tmp_path):
    p = write(tmp_path, GOOD + "\nthis is = = not toml\n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        scenario.load_file(p)


def test_missing_file(tmp_path):
    with pytest.raises(ScenarioError, match="cannot read"):
        scenario.load_file(tmp_path / "absent.toml")
    with pytest.raises(ScenarioError, match="cannot read"):
        scenario.load(str(tmp_path / "absent.toml"))


def test_scenario_error_is_a_value_error():
    assert issubclass(ScenarioError, ValueError)


def test_obstacles_not_an_array_names_the_field(tmp_path):
    text = GOOD.split("[[obstacles]]", 1)[0].replace(
        'name = "mini"', 'name = "mini"\nobstacles = 3'
    )
    p = write(tmp_path, text)
    with pytest.raises(ScenarioError, match=": obstacles: "):
        scenario.load_file(p)


def test_obstacles_as_a_table_is_rejected(tmp_path):
    # [obstacles] (a table) instead of [[obstacles]]: rejected, naming obstacles
    text = GOOD.replace("[[obstacles]]", "[obstacles]")
    p = write(tmp_path, text)
    with pytest.raises(ScenarioError, match="obstacles"):
        scenario.load_file(p)
