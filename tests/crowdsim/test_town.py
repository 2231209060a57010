import copy
import json

import numpy as np
import pytest

import crowdsim
from crowdsim.geometry import point_polyline_distance
from crowdsim.town import DEFAULT_TOWN, TownError, load_town, parse_town


@pytest.fixture(scope="module")
def doc():
    return json.loads(DEFAULT_TOWN.read_text())


def test_default_town_matches_the_paper_layout():
    town = crowdsim.load_town()
    assert town.path_names == ("A", "B", "C")
    assert [lm.id for lm in town.landmarks] == list(range(1, 13))
    kinds = {lm.id: lm.kind for lm in town.landmarks}
    assert {i for i, k in kinds.items() if k == "commercial"} == {1, 2, 3, 8}
    assert {i for i, k in kinds.items() if k == "mall"} == {4, 5}
    assert {i for i, k in kinds.items() if k == "residential"} == {6, 7, 9, 10}
    assert kinds[11] == "bazaar" and kinds[12] == "parking"
    maxima = {lm.id: lm.max_pedestrians for lm in town.landmarks}
    assert min(maxima[4], maxima[5]) >= 5 * max(maxima[i] for i in (6, 7, 9, 10))
    for lm in town.landmarks:
        assert len(lm.spawn_points) >= 10
    lengths = [p.length_m for p in town.paths]
    assert len(set(lengths)) == 3 and all(300 < L < 1000 for L in lengths)


def _capacity_within(town, path, radius):
    """Sum of landmark maxima whose spawn points come within `radius` of the path."""
    wp = town.path(path).waypoints
    return sum(
        lm.max_pedestrians
        for lm in town.landmarks
        if point_polyline_distance(lm.spawn_points, wp).min() <= radius
    )


def test_path_b_avoids_crowds_and_a_c_pass_the_malls():
    town = crowdsim.load_town()
    caps = {p: _capacity_within(town, p, 20.0) for p in town.path_names}
    assert caps["B"] < 0.75 * min(caps["A"], caps["C"])
    malls = [lm for lm in town.landmarks if lm.kind == "mall"]
    for p in ("A", "C"):
        wp = town.path(p).waypoints
        assert all(point_polyline_distance(m.spawn_points, wp).min() < 10 for m in malls)


def _expect_error(doc, *fragments):
    with pytest.raises(TownError) as e:
        parse_town(doc)
    for f in fragments:
        assert f in str(e.value), str(e.value)


def test_missing_landmark_kind(doc):
    bad = copy.deepcopy(doc)
    del bad["landmarks"][3]["kind"]
    _expect_error(bad, "landmarks[3].kind", "None")


def test_unknown_landmark_kind(doc):
    bad = copy.deepcopy(doc)
    bad["landmarks"][0]["kind"] = "stadium"
    _expect_error(bad, "landmarks[0].kind", "stadium")


def test_negative_maximum(doc):
    bad = copy.deepcopy(doc)
    bad["landmarks"][2]["max_pedestrians"] = -4
    _expect_error(bad, "landmarks[2].max_pedestrians", "-4")


def test_path_with_one_waypoint(doc):
    bad = copy.deepcopy(doc)
    bad["paths"]["B"]["waypoints"] = bad["paths"]["B"]["waypoints"][:1]
    _expect_error(bad, "paths.B.waypoints", "at least two")


def test_spawn_point_far_from_landmark(doc):
    bad = copy.deepcopy(doc)
    bad["landmarks"][5]["spawn_points"][7] = [900.0, 900.0]
    _expect_error(bad, "landmarks[5].spawn_points[7]", "900.0")


def test_too_few_spawn_points(doc):
    bad = copy.deepcopy(doc)
    bad["landmarks"][1]["spawn_points"] = bad["landmarks"][1]["spawn_points"][:4]
    _expect_error(bad, "landmarks[1].spawn_points", "at least 10")


def test_path_not_starting_at_start(doc):
    bad = copy.deepcopy(doc)
    bad["paths"]["A"]["waypoints"][0] = [100.0, 100.0]
    _expect_error(bad, "paths.A.waypoints", "start")


def test_duplicate_ids_and_bad_points(doc):
    bad = copy.deepcopy(doc)
    bad["landmarks"][1]["id"] = bad["landmarks"][0]["id"]
    _expect_error(bad, "landmarks[].id")
    bad = copy.deepcopy(doc)
    bad["start"] = [0.0, "north"]
    _expect_error(bad, "start", "north")


def test_file_errors(tmp_path):
    with pytest.raises(TownError, match="cannot be read"):
        load_town(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(TownError, match="not valid JSON"):
        load_town(tmp_path / "bad.json")


def test_user_town_round_trip(tmp_path, doc):
    (tmp_path / "mine.json").write_text(json.dumps(doc))
    town = load_town(tmp_path / "mine.json")
    assert np.allclose(town.path("A").waypoints, load_town().path("A").waypoints)
