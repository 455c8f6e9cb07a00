"""Console feed of the in-process rehearsal: the same Zenoh topics the mission controller
publishes (``site``, ``planner/state``, ``telemetry``, ``camera/frames``, ``perception``,
``events``; see docs/protocol.md), so ``revisit console`` can watch ``make demo``.

The feed never stops a rehearsal: if the bus cannot be opened (a port in use, a bad
endpoint) it says so once and the rehearsal goes on without it.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from mission.config import BusConfig


class RehearsalFeed:
    """Publishes a rehearsal's progress on the bus of ``bus_cfg`` (``enabled`` False when the
    bus could not be opened; every method is then a no-op)."""

    def __init__(self, bus_cfg: BusConfig, warn=print) -> None:
        self.bus = None
        self.error: str | None = None
        self.prior: list[tuple[float, float, float]] = []
        self.flown: list[tuple[float, float, float]] = []
        self.decisions: list[str] = []
        try:
            from mission.bus import Bus

            self.bus = Bus(bus_cfg)
        except Exception as exc:  # BusError and zenoh's own: the rehearsal goes on without a feed
            self.error = str(exc)
            warn(f"console feed off: {exc}")

    @property
    def enabled(self) -> bool:
        return self.bus is not None

    def _safe(self, fn, *args, **kwargs) -> None:
        if self.bus is None:
            return
        try:
            fn(*args, **kwargs)
        except Exception as exc:  # a feed failure must never end the rehearsal
            self.error = str(exc)

    def site(self, scene_dir: Path) -> None:
        if self.bus is None:
            return
        from mission.console.server import site_from_bundle

        self._safe(lambda: self.bus.publish_site(site_from_bundle(scene_dir, image_px=512)))

    def plan(self, stop_positions: np.ndarray) -> None:
        self.prior = [tuple(float(c) for c in p) for p in np.asarray(stop_positions).reshape(-1, 3)]
        self.state([], None, [])

    def state(self, ahead: list, target, hulls: list, timings: dict[str, float] | None = None) -> None:
        if self.bus is None:
            return
        from mission.bus import HullMsg, PlannerState

        def hull(t) -> HullMsg:
            return HullMsg(id=f"target_{int(t.id)}", vertices=np.asarray(t.hull_vertices).tolist(),
                           faces=np.asarray(t.hull_faces).tolist(), volume_m3=float(getattr(t, "volume", 0.0)))

        st = PlannerState(prior_path=self.prior, planned_path=[tuple(float(c) for c in p) for p in ahead],
                          flown_path=self.flown, target=None if target is None else hull(target),
                          hulls=[hull(t) for t in hulls], timings=timings or {}, decisions=self.decisions[-30:])
        self._safe(self.bus.publish_planner_state, st)

    def stop(self, position: np.ndarray, heading_deg: float, index: int, total: int, state: str = "flying") -> None:
        p = tuple(float(c) for c in np.asarray(position).reshape(3))
        self.flown.append(p)
        self._safe(self.bus.publish_telemetry if self.bus else None, state=state, armed=True, in_air=state != "landed",
                   position_enu=p, heading_deg=float(heading_deg), battery_pct=None, gnss_fix="sim",
                   link_quality=1.0, mission_index=int(index), mission_count=int(total))

    def frame(self, view_id: int, seq: int, jpeg: bytes, position: np.ndarray, rotation: np.ndarray, camera,
              t1_render: np.ndarray | None, diff_mask: np.ndarray | None, stats: dict[str, Any]) -> None:
        if self.bus is None:
            return
        from mission.bus import Frame, FrameMeta, Intrinsics, PoseAtExposure

        meta = FrameMeta(view_id=int(view_id), seq=int(seq), timestamp=time.time(),
                         pose=PoseAtExposure.from_arrays(position, rotation), intrinsics=Intrinsics.from_camera(camera),
                         source="rehearsal")
        self._safe(self.bus.publish_frame, Frame(jpeg=jpeg, meta=meta))
        self._safe(self.bus.publish_perception, int(view_id), int(seq), t1_render, diff_mask, stats)

    def event(self, message: str, kind: str = "log") -> None:
        self.decisions.append(message)
        self._safe(self.bus.publish_event if self.bus else None, message, kind=kind)

    def close(self) -> None:
        if self.bus is not None:
            try:
                self.bus.close()
            except Exception:
                pass
            self.bus = None
