"""User mistakes around ``revisit fly`` / ``revisit camera`` end in one clear message."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest

from mission.errors import RevisitError

ROOT = Path(__file__).resolve().parent.parent


def test_resume_of_a_folder_that_is_not_a_flight(tmp_path):
    from mission.controller import run_fly

    with pytest.raises(RevisitError, match="not a flight result folder"):
        run_fly(None, None, tmp_path, resume=tmp_path)


async def test_no_vehicle_on_the_link_is_a_clear_timeout(tmp_path):
    from conftest import write_box_bundle
    from mission.bus import free_tcp_port, loopback_config
    from mission.config import load_config
    from mission.controller import FlyOptions, fly_async

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    scene = write_box_bundle(tmp_path / "b", [(0.0, 0.0, 20.0, 20.0, 30.0)])
    cfg = load_config(None)
    cfg = cfg.model_copy(update={"vehicle": cfg.vehicle.model_copy(update={"connection_url": f"udpin://127.0.0.1:{port}"}),
                                 "bus": loopback_config(free_tcp_port(), listen=True)})
    with pytest.raises(RevisitError, match="no autopilot heard"):
        await fly_async(scene, cfg, tmp_path / "out", yes=True, options=FlyOptions(connect_timeout_s=1.0), quiet=True)
    assert (tmp_path / "out" / "log.jsonl").is_file()         # the attempt is journalled
    with pytest.raises(RevisitError, match="already holds a flight's log"):
        await fly_async(scene, cfg, tmp_path / "out", yes=True, options=FlyOptions(connect_timeout_s=1.0), quiet=True)


def test_camera_cli_bad_backend_exits_2():
    r = subprocess.run([sys.executable, "-m", "mission.cli", "camera", "--backend", "replay", "--source", "/nonexistent"],
                       cwd=str(ROOT), capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "not a folder of geotagged images" in r.stderr
