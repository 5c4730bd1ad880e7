"""Paths from QGroundControl `.plan` and `.waypoints` files (small files written here from the
format documentation: QGC's plan JSON, and `QGC WPL 110` with tab-separated fields
INDEX CURRENT FRAME COMMAND P1 P2 P3 P4 LAT LON ALT AUTOCONTINUE)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gcs.paths import PathError, make_path
from gcs.paths_qgc import EARTH_RADIUS_M, QgcFormatError, parse_plan, parse_waypoints

LAT0, LON0 = 52.0, 4.37   # home
DLAT_PER_M = math.degrees(1.0 / EARTH_RADIUS_M)
DLON_PER_M = DLAT_PER_M / math.cos(math.radians(LAT0))


def _ll(e_m, n_m):
    return LAT0 + n_m * DLAT_PER_M, LON0 + e_m * DLON_PER_M


def _plan(points_en, extra_items=()):
    items = []
    for k, (e, n) in enumerate(points_en):
        la, lo = _ll(e, n)
        items.append({"type": "SimpleItem", "autoContinue": True, "command": 16, "doJumpId": k + 1,
                      "frame": 3, "params": [0, 0, 0, None, la, lo, 0], "Altitude": 0, "AltitudeMode": 1,
                      "AMSLAltAboveTerrain": None})
    items[1:1] = list(extra_items)
    return {"fileType": "Plan", "version": 1, "groundStation": "QGroundControl",
            "geoFence": {"circles": [], "polygons": [], "version": 2},
            "rallyPoints": {"points": [], "version": 2},
            "mission": {"version": 2, "firmwareType": 3, "vehicleType": 10, "cruiseSpeed": 0.4,
                        "hoverSpeed": 0.4, "plannedHomePosition": [LAT0, LON0, 0], "items": items}}


SQUARE = [(0.0, 0.0), (4.0, 0.0), (4.0, 3.0), (0.0, 3.0)]


def test_plan_waypoints_in_local_metres_about_home(tmp_path):
    speed = {"type": "SimpleItem", "autoContinue": True, "command": 178, "doJumpId": 9, "frame": 2,
             "params": [1, 0.4, -1, 0, 0, 0, 0]}   # DO_CHANGE_SPEED: no position, skipped
    xy = parse_plan(json.dumps(_plan(SQUARE, [speed])))
    np.testing.assert_allclose(xy, np.array(SQUARE), atol=1e-3)
    f = tmp_path / "square.plan"
    f.write_text(json.dumps(_plan(SQUARE)))
    p = make_path(str(f))
    assert p.length == pytest.approx(4 + 3 + 4, abs=0.05)
    np.testing.assert_allclose(p.xy[0], [0, 0], atol=1e-3)
    np.testing.assert_allclose(p.xy[-1], [0, 3], atol=1e-3)


def test_plan_survey_complex_item_contributes_its_transects():
    sub = [{"type": "SimpleItem", "command": 16, "frame": 3, "params": [0, 0, 0, None, *_ll(e, n), 0]}
           for e, n in ((1.0, 1.0), (1.0, 2.0))]
    survey = {"type": "ComplexItem", "complexItemType": "survey", "version": 5,
              "TransectStyleComplexItem": {"Items": sub}}
    xy = parse_plan(json.dumps(_plan([(0, 0), (5, 0)], [survey])))
    np.testing.assert_allclose(xy, [[0, 0], [1, 1], [1, 2], [5, 0]], atol=1e-3)


def _wpl(rows):
    return "QGC WPL 110\n" + "".join("\t".join(str(v) for v in r) + "\n" for r in rows)


def test_waypoints_file_home_is_the_origin_not_a_waypoint(tmp_path):
    rows = [(0, 1, 0, 16, 0, 0, 0, 0, LAT0, LON0, 0, 1)]
    for k, (e, n) in enumerate([(1.0, 0.5), (3.0, 0.5), (3.0, 2.5)], start=1):
        la, lo = _ll(e, n)
        rows.append((k, 0, 3, 16, 0, 0, 0, 0, f"{la:.10f}", f"{lo:.10f}", 0, 1))
    rows.append((4, 0, 3, 178, 1, 0.4, -1, 0, 0, 0, 0, 1))
    xy = parse_waypoints(_wpl(rows))
    np.testing.assert_allclose(xy, [[1, 0.5], [3, 0.5], [3, 2.5]], atol=2e-3)
    f = tmp_path / "m.waypoints"
    f.write_text(_wpl(rows))
    assert make_path(str(f)).length == pytest.approx(4.0, abs=0.05)


def test_local_ned_items_become_enu():
    rows = [(1, 0, 1, 16, 0, 0, 0, 0, 0.0, 0.0, 0, 1), (2, 0, 1, 16, 0, 0, 0, 0, 2.0, 1.0, 0, 1)]
    np.testing.assert_allclose(parse_waypoints(_wpl(rows)), [[0, 0], [1, 2]])


@pytest.mark.parametrize("text, msg", [
    ("not json", "not JSON"),
    (json.dumps({"fileType": "Fence"}), "not a QGroundControl plan"),
    (json.dumps(_plan([(0, 0)])), "at least 2 waypoints"),
    (json.dumps({"fileType": "Plan", "mission": {"items": [{"type": "SimpleItem", "command": 16}]}}),
     "mission item 0: malformed"),
])
def test_bad_plans_are_named_errors(text, msg):
    with pytest.raises(QgcFormatError, match=msg):
        parse_plan(text, "x.plan")


def test_bad_waypoints_files_are_named_errors(tmp_path):
    with pytest.raises(QgcFormatError, match="line 1"):
        parse_waypoints("hello\n")
    with pytest.raises(QgcFormatError, match="line 2: expected 12 fields"):
        parse_waypoints("QGC WPL 110\n0\t1\t0\t16\n")
    with pytest.raises(QgcFormatError, match="out of range"):
        parse_waypoints(_wpl([(1, 0, 3, 16, 0, 0, 0, 0, 95.0, 4.0, 0, 1), (2, 0, 3, 16, 0, 0, 0, 0, 52, 4, 0, 1)]))
    f = tmp_path / "bad.plan"
    f.write_text("{")
    with pytest.raises(PathError, match="bad.plan"):
        make_path(str(f))
