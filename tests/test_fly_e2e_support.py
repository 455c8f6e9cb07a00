"""Loopback harness of the end-to-end flight tests: sitl-lite (real MAVLink over UDP
127.0.0.1), the camera node (sim back end, its own Zenoh session connecting to the ground
station) and ``revisit fly``'s controller (MAVSDK + a Zenoh session listening on a
loopback TCP port, as ``field_configs/rehearsal.yaml`` has it)."""

from __future__ import annotations

import asyncio
import json
import socket
from contextlib import asynccontextmanager
from pathlib import Path

import numpy as np
import yaml


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tiny_scene(root: Path) -> Path:
    from rehearsal_scenes import write_textured_bundle

    if (root / "scene.yaml").is_file():
        return root
    return write_textured_bundle(root, [(0, 0, 24, 24, 30)], [(0, 0, 24, 24, 30), (40, 30, 30, 24, 25)], size=160.0,
                                 changes=[("c01", "added", (40, 30, 30, 24, 25))])


def tiny_config(path: Path, width: int = 320, safe_height: float = 70.0, spacing: float = 6.0,
                home=(0.0, -60.0, 0.0)) -> Path:
    """320 px camera, view plane at 70 m, full-scale feature detection: on ``tiny_scene``
    the rehearsal finds the added building after 11 stops."""
    from rehearsal_scenes import small_config

    small_config(path, width=width)
    c = yaml.safe_load(path.read_text())
    c["planning"].update(safe_height_m=safe_height, sample_spacing_m=spacing)
    c["vehicle"]["home_enu"] = list(home)
    c["perception"]["detect_scale"] = 1.0
    # the emulator runs x30 while the ground station works in wall time (captures,
    # perception): the vehicle hovers 30x longer in sim time than it would for real
    c["vehicle"]["battery_capacity_wh"] = 600.0
    c["bus"].update(capture_timeout_s=2.0, capture_retries=2)
    path.write_text(yaml.safe_dump(c, sort_keys=False))
    return path


class Harness:
    """Emulator + camera node; ``cfg`` is the controller's configuration (URL, bus).

    ``camera_mavlink``: the camera node reads the vehicle's pose from the emulator's
    second MAVLink stream (``--extra-port``, ``mission.camera_node.MavlinkPose``) instead
    of the pose hint in each request."""

    def __init__(self, scene: Path, config: Path, speedup: float = 30.0, camera_mavlink: bool = False) -> None:
        from mission.bus import Bus, free_tcp_port, loopback_config
        from mission.camera_node import CameraNode, MavlinkPose, SimBackend
        from mission.config import load_config
        from mission.sitl.emulator import sitl_from_config

        base = load_config(config)
        self.scene = Path(scene)
        self.port, self.bus_port = free_udp_port(), free_tcp_port()
        self.cfg = base.model_copy(update={
            "vehicle": base.vehicle.model_copy(update={"connection_url": f"udpin://127.0.0.1:{self.port}"}),
            "bus": loopback_config(self.bus_port, listen=True, base=base.bus)})
        self.camera_port = free_udp_port() if camera_mavlink else None
        self.sim = sitl_from_config(self.cfg, scene=self.scene, port=self.port, speedup=speedup,
                                    extra_ports=[self.camera_port] if camera_mavlink else ()).start()
        self.node_bus = Bus(loopback_config(self.bus_port, listen=False, base=base.bus))
        backend = SimBackend(self.scene, self.cfg)
        self.poses = None
        if camera_mavlink:
            self.poses = MavlinkPose(f"udpin://127.0.0.1:{self.camera_port}", backend.geo,
                                     system_id=self.cfg.vehicle.system_id).start()
        self.node = CameraNode(self.node_bus, backend, self.cfg.camera, mavlink=self.poses, rig=self.cfg.rig).start()

    def console_bus(self):
        """A console's session: joins the controller's listener."""
        from mission.bus import Bus, joining_config

        return Bus(joining_config(self.cfg.bus))

    def write_config(self, path: Path) -> Path:
        path.write_text(yaml.safe_dump(self.cfg.model_dump(mode="json"), sort_keys=False))
        return path

    def close(self) -> None:
        self.node.close()
        self.node_bus.close()
        if self.poses is not None:
            self.poses.close()
        self.sim.stop()


@asynccontextmanager
async def harness(scene: Path, config: Path, speedup: float = 30.0, camera_mavlink: bool = False):
    h = Harness(scene, config, speedup, camera_mavlink)
    try:
        yield h
    finally:
        h.close()


def records(out: Path, kind: str | None = None) -> list[dict]:
    from mission.journal import replay

    return [r for r in replay(out) if kind is None or r["kind"] == kind]


def count_kind(out: Path, kind: str) -> int:
    p = Path(out) / "log.jsonl"
    if not p.is_file():
        return 0
    needle = f'"kind":"{kind}"'.encode()
    return sum(1 for line in p.read_bytes().split(b"\n") if needle in line)


async def when(predicate, timeout: float = 60.0, period: float = 0.05) -> None:
    """Wait (asynchronously) until ``predicate()``."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while not predicate():
        if loop.time() > end:
            raise TimeoutError("condition not met")
        await asyncio.sleep(period)


def accepted_missions(sim) -> int:
    """Missions (type 0) the emulator committed, from its event log."""
    return sum(1 for e in sim.events if "upload accepted: type 0" in e)


def summary(out: Path) -> dict:
    return json.loads((Path(out) / "summary.json").read_text())


def interrupted_uploads(out: Path) -> list[tuple[int, int]]:
    """(session, segment) of the uploads a decision started and no record closed: only a
    controller killed mid-transaction leaves one (segment ids restart per session)."""
    session, opened, closed = 0, set(), set()
    for r in records(out):
        if r["kind"] in ("start", "resume_start"):
            session += 1
        elif r["kind"] == "decision" and r.get("upload"):
            opened.add((session, r["segment"]))
        elif r["kind"] in ("upload", "upload_failed", "upload_abandoned") and "segment" in r:
            closed.add((session, r["segment"]))
    last = session
    return sorted(k for k in opened - closed if k[0] < last)


def check_result_folder(out: Path, sim) -> dict:
    """Contract files, a frame set per view, the log's uploads all verified and flown."""
    from mission.journal import validate_summary

    s = summary(out)
    validate_summary(s)
    for name in ("log.jsonl", "path.geojson", "changes.geojson", "feasibility.txt", "feasibility.png",
                 "config.resolved.yaml", "planner_state.json"):
        assert (out / name).is_file(), name
    frames = records(out, "frame")
    assert len({r["view_id"] for r in frames}) == s["views_flown"] == len(frames)
    for r in frames:
        meta = json.loads((out / r["meta"]).read_text())
        assert (out / r["image"]).is_file() and (out / r["mask"]).is_file() and (out / r["t1_render"]).is_file()
        pose = meta["pose_at_exposure"]
        assert len(pose["position_enu"]) == 3 and np.asarray(pose["rotation_cam2world"]).shape == (3, 3)
        assert "stats" in meta and meta["seq"] == r["seq"] and meta["view_id"] == r["view_id"]
        assert np.linalg.norm(np.asarray(meta["planned_position"]) - np.asarray(pose["position_enu"])) < 6.0
    ups = records(out, "upload")
    # the vehicle only ever held missions the controller sent whole: each verified upload, plus
    # at most one per attempt that reached the vehicle but whose confirmation was lost (it is
    # then re-sent and verified; never a partial mission), plus at most one per transaction
    # a killed controller left without an outcome (decided, sent, no record after)
    unconfirmed = [r for r in records(out, "upload_failed") if r.get("reason") == "unconfirmed"]
    assert len(ups) <= accepted_missions(sim) <= len(ups) + len(unconfirmed) + len(interrupted_uploads(out))
    st = sim.state()
    assert st.landed and not st.armed and np.hypot(st.north_m, st.east_m) < 1.5
    path = json.loads((out / "path.geojson").read_text())
    assert sum(f["properties"]["n_points"] for f in path["features"]) > 10
    return s
