"""Kinematic vehicle of the rehearsal: trapezoidal legs, climb limit, yaw rate, captures."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mission.config import VehicleConfig


def test_leg_time_profiles():
    from mission.kinematics import leg_time

    # long leg: cruise + one accel/decel overhead of v/a
    assert leg_time(100.0, 10.0, 2.0) == pytest.approx(100 / 10 + 10 / 2)
    # short leg: triangular profile
    assert leg_time(10.0, 10.0, 2.0) == pytest.approx(2 * math.sqrt(10 / 2))
    assert leg_time(0.0, 10.0, 2.0) == 0.0


def test_flight_take_off_legs_yaw_capture_return():
    from mission.kinematics import KinematicVehicle

    cfg = VehicleConfig(cruise_speed_m_s=10.0, climb_speed_m_s=2.0, max_accel_m_s2=2.0, yaw_rate_deg_s=30.0, capture_time_s=1.5)
    v = KinematicVehicle(cfg, np.zeros(3))
    t_climb = v.take_off(100.0)
    assert t_climb == pytest.approx(100 / 2 + 2 / 2)  # climb speed limits the vertical leg
    t = v.fly_to(np.array([100.0, 0.0, 100.0]), heading_deg=0.0)
    assert t == pytest.approx(10 + 5)
    t_yaw = v.fly_to(np.array([101.0, 0.0, 100.0]), heading_deg=180.0)
    assert t_yaw == pytest.approx(180 / 30)  # the turn is slower than the 1 m hop
    v.capture()
    v.return_home()
    assert v.distance_m == pytest.approx(100 + 100 + 1 + 101 + 100)
    assert v.captures == 1
    track = v.track_array
    assert track.shape[1] == 4 and np.all(np.diff(track[:, 0]) >= 0)
    assert np.allclose(track[-1, 1:], 0.0)
