"""Mission items as plain values (mission.mission_items) and the one-adapter rule."""

from __future__ import annotations

import math
import re
from dataclasses import replace
from pathlib import Path

import pytest

from mission.mission_items import (
    MISSION_TYPE_FENCE,
    NAV_FENCE_POLYGON_VERTEX_INCLUSION,
    fence_polygon,
    gimbal_pitch_yaw,
    image_capture,
    renumber,
    same_mission,
    waypoint,
)

ROOT = Path(__file__).resolve().parent.parent


def test_renumber_sets_seq_and_exactly_one_current():
    items = renumber([waypoint(60.0, 25.0, 30.0), gimbal_pitch_yaw(-45.0), image_capture(), waypoint(60.001, 25.0, 30.0)], 1)
    assert [i.seq for i in items] == [0, 1, 2, 3] and [i.current for i in items] == [0, 1, 0, 0]
    assert items[0].x == 600_000_000 and items[0].y == 250_000_000 and items[0].frame == 6
    with pytest.raises(ValueError):
        renumber(items, 4)


def test_same_mission_compares_as_float32_and_ignores_current():
    a = renumber([waypoint(60.0, 25.0, 30.1), gimbal_pitch_yaw(-45.0)])
    b = [replace(a[0], current=0, z=float(__import__("numpy").float32(30.1))), a[1]]  # float32 round trip, NaN params
    assert math.isnan(a[1].param3) and same_mission(a, b)
    assert not same_mission(a, [replace(a[0], z=30.2), a[1]])
    assert not same_mission(a, a[:1])


def test_fence_polygon_items():
    ring = [(60.0, 25.0), (60.0, 25.01), (60.01, 25.01), (60.0, 25.0)]   # closed ring -> 3 vertices
    f = fence_polygon(ring)
    assert len(f) == 3 and all(i.command == NAV_FENCE_POLYGON_VERTEX_INCLUSION and i.param1 == 3.0 for i in f)
    assert all(i.mission_type == MISSION_TYPE_FENCE for i in f) and [i.seq for i in f] == [0, 1, 2]
    with pytest.raises(ValueError):
        fence_polygon([(60.0, 25.0), (60.0, 25.01)])
    with pytest.raises(ValueError):
        waypoint(float("nan"), 25.0, 10.0)


def test_only_the_adapter_imports_mavsdk():
    pattern = re.compile(r"^\s*(import mavsdk|from mavsdk)", re.MULTILINE)
    offenders = [str(p.relative_to(ROOT)) for d in ("mission", "planning", "perception")
                 for p in (ROOT / d).rglob("*.py") if pattern.search(p.read_text())]
    assert offenders == ["mission/vehicle.py"]
