"""Replay a flown result folder through perception and the change tracker (``revisit replay``).

A flight's frames are its most expensive data: flying them again to try a perception
setting costs a battery, a rehearsal of a large city half an hour and a different path
each time (the path follows the detections). ``replay`` feeds the frames of a result
folder (a rehearsal or a real flight), in the order they were captured, to
``perception.pipeline.ChangePerception`` and ``perception.track.TargetTracker`` with the
configuration given (by default the one the flight used) and closes the current target
where the flight's log closed it (``target_done`` records: the exploration decisions of
the flight are kept, only perception and tracking run again). With the flight's own code
and configuration it reproduces the flight's change hulls; with a new one it gives an A/B
comparison on the same images, which live flights of the same scene cannot.

Writes a new result folder (``shared/design/scene-bundle.md``): ``summary.json`` (views,
path and flight time of the source flight, the replayed changes, ``replay_of``),
``changes/*.ply``, ``changes.geojson``, ``path.geojson`` (the source's), ``frames/`` (the
source images with the new masks and sidecars),
``log.jsonl``, ``config.resolved.yaml`` and ``report.html``. The source is only read.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from mission.errors import RevisitError


@dataclass(frozen=True)
class ReplayFrame:
    """One captured frame of a result folder: the image file, the pose perception is given
    (the reported pose at exposure), the vehicle position the tracker is given (the planned
    stop, as the flight gave it) and the capture time."""

    view_id: int
    seq: int
    image: Path
    position: np.ndarray
    rotation: np.ndarray
    drone_position: np.ndarray
    timestamp: float
    meta: dict


def frame_of(out_dir: Path, meta: dict) -> ReplayFrame:
    """A ``ReplayFrame`` from a frame sidecar of a rehearsal (``reported_position``,
    ``true_position``) or of a flight (``pose_at_exposure``, ``planned_position``)."""
    try:
        if "pose_at_exposure" in meta:
            pose = meta["pose_at_exposure"]
            pos, rot = pose["position_enu"], pose["rotation_cam2world"]
            drone = meta.get("planned_position", pos)
            ts = float(meta.get("timestamp", 0.0) or 0.0)
        else:
            pos, rot = meta["reported_position"], meta["reported_rotation"]
            drone = meta.get("true_position", pos)
            ts = float(meta.get("flight_time_s", 0.0) or 0.0)
        image = out_dir / meta["files"]["image"]
        frame = ReplayFrame(int(meta["view_id"]), int(meta["seq"]), image, np.asarray(pos, float).reshape(3),
                            np.asarray(rot, float).reshape(3, 3), np.asarray(drone, float).reshape(3), ts, meta)
    except (KeyError, TypeError, ValueError) as exc:
        raise RevisitError(f"{out_dir}: frame sidecar of view {meta.get('view_id', '?')} lacks a pose ({exc})") from None
    return frame


def replay_events(out_dir: Path) -> Iterator[tuple[str, ReplayFrame | dict]]:
    """The source flight's perception events in log order: ``("frame", ReplayFrame)`` for
    each journalled frame and ``("target_done", record)`` where the flight closed its
    current target."""
    from mission.journal import replay

    for rec in replay(out_dir):
        if rec["kind"] == "frame":
            meta_path = out_dir / rec["meta"]
            try:
                meta = json.loads(meta_path.read_text())
            except (OSError, json.JSONDecodeError) as exc:
                raise RevisitError(f"{meta_path}: cannot read the frame sidecar ({exc})") from None
            yield "frame", frame_of(out_dir, meta)
        elif rec["kind"] == "target_done":
            yield "target_done", rec


def _source_scene(src: Path) -> Path | None:
    marker = src / "rehearsal.json"
    if marker.is_file():
        try:
            return Path(json.loads(marker.read_text())["scene"])
        except (json.JSONDecodeError, KeyError):
            pass
    from mission.journal import replay

    for rec in replay(src):
        if rec["kind"] in ("start", "resume_start") and rec.get("scene_dir"):
            return Path(rec["scene_dir"])
    return None


def _track_enu(src: Path, geo) -> np.ndarray:
    """The flown trajectory of ``path.geojson`` in ENU (for the report's picture)."""
    try:
        fc = json.loads((src / "path.geojson").read_text())
        coords = [c for f in fc["features"] for c in f["geometry"]["coordinates"]]
    except (OSError, json.JSONDecodeError, KeyError, TypeError):
        return np.zeros((0, 3))
    if not coords:
        return np.zeros((0, 3))
    lla = np.array([[c[1], c[0], c[2]] for c in coords], float)
    return np.asarray(geo.geodetic2enu(lla), float).reshape(-1, 3)


def run_replay(result_dir: Path, out: Path, *, scene_dir: Path | None = None, config: Path | None = None,
               quiet: bool = False, report: bool = True, max_frames: int | None = None) -> dict:
    """Replay ``result_dir``'s frames into the new result folder ``out``; returns its summary.

    ``scene_dir``: the T1 bundle (default: the one the source names); ``config``: the
    field config whose perception and tracker settings to use (default: the source's
    ``config.resolved.yaml``); ``max_frames`` stops early (tests)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from mission.config import dump_config, load_config
    from mission.journal import Journal, LOG_NAME
    from perception.pipeline import ChangePerception, FrameError, FrameInput
    from perception.track import TargetTracker, confirmation_log, reported_targets
    from planning.scene import load_bundle

    console = Console(stderr=True, quiet=quiet)
    src, out = Path(result_dir), Path(out)
    if not (src / LOG_NAME).is_file() or not (src / "summary.json").is_file():
        raise RevisitError(f"{src}: not a finished result folder (needs log.jsonl and summary.json)")
    if out.resolve() == src.resolve():
        raise RevisitError(f"--out {out} is the source folder: a replay writes a new result folder")
    if (out / LOG_NAME).exists():
        raise RevisitError(f"{out} already holds a result folder: pick another --out")
    try:
        source_summary = json.loads((src / "summary.json").read_text())
    except json.JSONDecodeError as exc:
        raise RevisitError(f"{src / 'summary.json'}: not valid JSON ({exc})") from None
    if config is None:
        config = src / "config.resolved.yaml"
        if not config.is_file():
            raise RevisitError(f"{src}: no config.resolved.yaml; give the flight's config with --config")
    cfg = load_config(config)
    scene_dir = Path(scene_dir) if scene_dir is not None else _source_scene(src)
    if scene_dir is None:
        raise RevisitError(f"{src}: the log names no scene; give the T1 bundle with --scene")
    bundle = load_bundle(scene_dir, with_t2=False, texture_budget_mb=cfg.perception.texture_budget_mb)
    events = list(replay_events(src))
    n_frames = sum(1 for k, _ in events if k == "frame")
    if n_frames == 0:
        raise RevisitError(f"{src}: the log holds no frames to replay")

    out.mkdir(parents=True, exist_ok=True)
    dump_config(cfg, out / "config.resolved.yaml")
    journal = Journal(out)
    journal.record("replay_start", replay_of=str(src), scene_dir=str(scene_dir), config=str(config), frames=n_frames)
    perception = ChangePerception(bundle.t1, cfg.camera, cfg.perception, t1_lighting=bundle.t1_lighting)
    tracker = TargetTracker.from_config(cfg.planning.phi, cfg.perception)
    frame_times: list[float] = []
    done, errors = 0, 0
    total = n_frames if max_frames is None else min(n_frames, max_frames)
    progress = Progress(TextColumn("[bold blue]replay"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                        TimeElapsedColumn(), console=console, transient=False)
    try:
        with progress:
            task = progress.add_task("replay", total=total, info="")
            for kind, ev in events:
                if kind == "target_done":
                    # the flight's area, wherever the replay tracks it; a log from before
                    # 2026-12-24 has no centroid: the replay's current area
                    c = ev.get("centroid_enu")
                    t = tracker.finish_nearest(c) if c is not None else tracker.finish_current()
                    journal.record("target_done", target_id=ev.get("target_id"), replayed=True,
                                   closed=None if t is None else t.id)
                    continue
                if done >= total:
                    break
                fr: ReplayFrame = ev
                try:
                    jpeg = fr.image.read_bytes()
                except OSError as exc:
                    raise RevisitError(f"{fr.image}: frame image missing ({exc})") from None
                tf = time.perf_counter()
                res = None
                try:
                    res = perception.process(FrameInput.from_jpeg(fr.view_id, jpeg, fr.position, fr.rotation, fr.timestamp))
                except FrameError as exc:
                    errors += 1
                    journal.record("frame_error", view_id=fr.view_id, error=str(exc))
                frame_times.append(time.perf_counter() - tf)
                meta = {k: v for k, v in fr.meta.items() if k not in ("view_id", "seq", "files", "stats", "timings", "clusters",
                                                                       "refined_position", "refined_rotation")}
                if res is not None:
                    meta.update({"refined_position": res.refined_position, "refined_rotation": res.refined_rotation,
                                 "stats": {k: v for k, v in res.stats.items() if isinstance(v, (int, float, str, bool))},
                                 "timings": res.timings, "clusters": len(res.clusters)})
                journal.write_frame(fr.view_id, fr.seq, jpeg, meta, None if res is None else res.diff_mask)
                tracker.update(res.clusters if res is not None else [], fr.drone_position)
                done += 1
                progress.update(task, advance=1, info=f"targets {len(tracker.done) + (tracker.current is not None) + len(tracker.queue)}")
    except BaseException as exc:  # a partial folder keeps its log, closed, with the reason
        journal.record("replay_failed", error=repr(exc), frames=done)
        journal.close()
        raise

    targets = reported_targets(tracker, cfg.perception, perception)
    journal.record("confirmation", areas=confirmation_log(tracker))
    hulls = [(t.hull_vertices, t.hull_faces) for t in targets]
    records = journal.write_hulls(hulls, bundle.geo, properties=[t.properties() for t in targets])
    if (src / "path.geojson").is_file():
        shutil.copy2(src / "path.geojson", out / "path.geojson")
    source_timing = dict(source_summary.get("timing_s", {}))
    summary = {
        "scene": source_summary.get("scene", bundle.name),
        "method": source_summary.get("method", "revisit"),
        "views_flown": int(source_summary.get("views_flown", done)),
        "stops_flown": source_summary.get("stops_flown"),
        "path_length_m": float(source_summary.get("path_length_m", 0.0)),
        "flight_time_s": float(source_summary.get("flight_time_s", 0.0)),
        "prior_views": int(source_summary.get("prior_views", 0)),
        "changes": [r.summary_entry() for r in records],
        "timing_s": {"prior_planning": float(source_timing.get("prior_planning", 0.0)),
                     "nbv_step_mean": float(source_timing.get("nbv_step_mean", 0.0)),
                     "perception_frame_mean": round(float(np.mean(frame_times)), 4) if frame_times else 0.0},
        "replay_of": str(src),
        "replay": {"frames": done, "frames_in_source": n_frames, "frame_errors": errors,
                   "config": str(config), "scene_dir": str(scene_dir)},
    }
    summary = journal.write_summary(summary)
    journal.record("end", frames=done, changes=len(records))
    journal.close()
    if report:
        from mission.report import write_report

        track = _track_enu(src, bundle.geo)
        stops = _view_records(src)
        prior = np.array([s["position_enu"] for s in stops if s.get("mode") == "prior"], float).reshape(-1, 3)
        home = np.asarray(source_summary.get("home_enu", track[0] if len(track) else [0.0, 0.0, 0.0]), float)
        write_report(out, bundle, summary, plan_positions=prior, home=home, track=track, stops=stops, hulls=hulls,
                     properties=[t.properties() for t in targets])
    console.print(f"[green]replayed[/] {done} frames of {src} ({np.mean(frame_times) if frame_times else 0:.2f} s per frame): "
                  f"{len(records)} changes -> {out}")
    return summary


def _view_records(src: Path) -> list[dict]:
    from mission.journal import replay

    return [r for r in replay(src) if r["kind"] == "view" and "position_enu" in r and "mode" in r]
