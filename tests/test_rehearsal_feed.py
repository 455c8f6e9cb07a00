"""`revisit rehearse` publishes the controller's console topics, so `make demo` can be watched."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import yaml

from mission.bus import Bus, free_tcp_port, loopback_config
from mission.rehearsal import run_rehearsal


def test_rehearsal_feeds_the_console_topics(tmp_path: Path):
    from test_fly_e2e_support import tiny_config, tiny_scene

    scene = tiny_scene(tmp_path / "scene")
    cfg_path = tiny_config(tmp_path / "cfg.yaml")
    port = free_tcp_port()
    cfg = yaml.safe_load(cfg_path.read_text())
    cfg["bus"] = {"mode": "peer", "connect": [f"tcp/127.0.0.1:{port}"], "listen": [], "multicast_scouting": False}
    cfg_path.write_text(yaml.safe_dump(cfg, sort_keys=False))

    got: dict[str, list] = {"planner/state": [], "telemetry": [], "camera/frames": []}
    lock = threading.Lock()

    def keep(topic):
        def cb(msg):
            with lock:
                got[topic].append(msg)
        return cb

    with Bus(loopback_config(port, listen=True)) as watcher:  # a console stand-in, up first
        for topic in got:
            watcher.subscribe(topic, keep(topic))
        summary = run_rehearsal(scene, cfg_path, tmp_path / "out", max_stops=5, quiet=True, report=False, watch=True)
        time.sleep(0.5)
    assert summary["views_flown"] > 0
    with lock:
        states, tele, frames = list(got["planner/state"]), list(got["telemetry"]), list(got["camera/frames"])
    assert states and len(states[-1].prior_path) > 0 and len(states[-1].flown_path) >= 1
    assert tele and tele[-1].position_enu is not None
    assert frames and frames[-1].meta.source == "rehearsal" and len(frames[-1].jpeg) > 1000


def test_feed_off_when_the_bus_cannot_open(tmp_path: Path):
    from mission.config import BusConfig
    from mission.rehearsal_feed import RehearsalFeed

    msgs: list[str] = []
    feed = RehearsalFeed(BusConfig(listen=["tcp/not-an-endpoint"]), warn=msgs.append)
    assert not feed.enabled and msgs and "console feed off" in msgs[0]
    feed.stop([0.0, 0.0, 1.0], 0.0, 0, 1)  # every call is a no-op, never an error
    feed.close()
