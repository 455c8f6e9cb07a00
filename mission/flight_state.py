"""The flight's state in the log: the tracker as JSON, its targets by digest, the planner
state's growing columns by their new entries (docs/controller.md, 'Result folder').

After every stop the mission controller journals a ``planner_state`` record from which
``revisit fly --resume`` rebuilds planner and tracker. Written whole, it would grow with the
flight and the log with its square; so each target version is a ``target`` record written
once (``journal_targets``), and the columns that only grow are written as their tail
(``journal_columns``). ``planner_states`` puts a log's records back together. Pure: dicts in,
dicts out; the controller does the writing.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np

from mission.errors import RevisitError


def _thinned(a, seed: int, max_points: int, decimals: int) -> list:
    a = np.asarray(a, float).reshape(-1, 3)
    if len(a) > max_points:
        a = a[np.random.default_rng(seed).choice(len(a), max_points, replace=False)]
    return np.round(a, decimals).tolist()


def _target_to_dict(t, max_points: int = 1500) -> dict:
    """One ``perception.track.Target`` as JSON: every field, the point sets thinned to
    ``max_points`` (the log's size), so that a resumed flight confirms and reports the same."""
    return {"id": int(t.id), "kind": t.kind, "volume": float(t.volume), "updates": int(t.updates),
            "history": list(t.history)[-20:], "points": _thinned(t.points, int(t.id), max_points, 3),
            "hull_vertices": np.round(np.asarray(t.hull_vertices, float), 4).tolist(),
            "hull_faces": np.asarray(t.hull_faces, int).tolist(), "support": int(t.support),
            "seen_from": np.round(np.asarray(t.seen_from, float).reshape(-1, 3), 2).tolist(),
            "core": _thinned(t.core, int(t.id) + 1, max_points, 3),
            "confirmation": None if t.confirmation is None else dict(t.confirmation),
            "split_of": None if t.split_of is None else int(t.split_of),
            "footprint": None if t.footprint is None else dict(t.footprint),
            "trim": None if t.trim is None else dict(t.trim), "excavation": bool(t.excavation),
            "completed": sorted(int(a) for a in t.completed)}


def tracker_to_dict(tracker) -> dict:
    """A ``perception.track.TargetTracker`` as JSON (points thinned for the log): its
    settings, its targets and its frame bookkeeping (which tentative areas to forget, the ids
    given to split parts), everything ``tracker_from_dict`` needs to go on as before."""
    return {"phi": tracker.phi, "gap_m": tracker.gap_m, "union_excavations": tracker.union_excavations,
            "min_updates": tracker.min_updates, "tentative_frames": tracker.tentative_frames,
            "stronger": tracker.stronger, "refine_off_nadir_deg": tracker.refine_off_nadir_deg,
            "partial_inside": tracker.partial_inside, "cross_kind_gap_m": tracker.cross_kind_gap_m,
            "guard_completion": tracker.guard_completion, "next_id": int(tracker._next_id), "frame": int(tracker._frame),
            "seen": {str(k): int(v) for k, v in tracker._seen.items()},
            "split_ids": {str(k): [int(i) for i in v] for k, v in tracker._split_ids.items()},
            "last_position": np.asarray(tracker._last_position, float).tolist(),
            "current": None if tracker.current is None else _target_to_dict(tracker.current),
            "queue": [_target_to_dict(t) for t in tracker.queue], "done": [_target_to_dict(t) for t in tracker.done]}


def tracker_from_dict(d: dict):
    """The tracker of ``tracker_to_dict`` (records written before a key existed get its default)."""
    from perception.track import Target, TargetTracker

    def mk(r):
        if r is None:
            return None
        return Target(np.asarray(r["points"], float).reshape(-1, 3), np.asarray(r["hull_vertices"], float).reshape(-1, 3),
                      np.asarray(r["hull_faces"], np.int64).reshape(-1, 3), r["kind"], int(r["id"]), float(r["volume"]),
                      int(r["updates"]), list(r["history"]), int(r.get("support", 0)),
                      np.asarray(r.get("seen_from", []), float).reshape(-1, 3),
                      core=np.asarray(r.get("core", []), float).reshape(-1, 3), confirmation=r.get("confirmation"),
                      split_of=r.get("split_of"), footprint=r.get("footprint"), trim=r.get("trim"),
                      excavation=bool(r.get("excavation", False)),
                      completed=frozenset(int(a) for a in r.get("completed", [])))

    defaults = TargetTracker()
    tr = TargetTracker(phi=d["phi"], gap_m=d["gap_m"], union_excavations=bool(d.get("union_excavations", True)),
                       min_updates=int(d.get("min_updates", defaults.min_updates)),
                       tentative_frames=int(d.get("tentative_frames", defaults.tentative_frames)),
                       stronger=float(d.get("stronger", defaults.stronger)),
                       refine_off_nadir_deg=float(d.get("refine_off_nadir_deg", defaults.refine_off_nadir_deg)),
                       partial_inside=float(d.get("partial_inside", defaults.partial_inside)),
                       cross_kind_gap_m=float(d.get("cross_kind_gap_m", defaults.cross_kind_gap_m)),
                       guard_completion=bool(d.get("guard_completion", False)))  # a log from before the guard
    tr._next_id = int(d["next_id"])
    tr._frame = int(d.get("frame", 0))
    tr._seen = {int(k): int(v) for k, v in d.get("seen", {}).items()}
    tr._split_ids = {int(k): [int(i) for i in v] for k, v in d.get("split_ids", {}).items()}
    tr._last_position = np.asarray(d["last_position"], float)
    tr._current = mk(d["current"])
    tr._queue = [mk(r) for r in d["queue"]]
    tr._done = [mk(r) for r in d["done"]]
    return tr


def journal_targets(state: dict, journalled: set[str]) -> tuple[dict, list[dict]]:
    """The tracker state of ``tracker_to_dict`` with each target replaced by ``{'ref':
    digest}``, and the targets not yet in the journal (``journalled``: their digests, updated).

    The controller journals the tracker after every view; written whole, the explored areas
    would be written again at each step and the log would grow with the square of the flight.
    A target is journalled once per version (a ``target`` record); ``resolve_targets`` puts
    the state back together."""
    new: list[dict] = []

    def ref(t):
        if t is None:
            return None
        h = hashlib.sha1(json.dumps(t, sort_keys=True).encode()).hexdigest()[:20]
        if h not in journalled:
            journalled.add(h)
            new.append({"digest": h, "target": t})
        return {"ref": h}

    out = dict(state, current=ref(state["current"]), queue=[ref(t) for t in state["queue"]],
               done=[ref(t) for t in state["done"]])
    return out, new


#: The columns of a ``planner_state`` record that only grow during a flight (the stops made
#: online, the visited stops, the explored targets, the step and frame times):
#: ``journal_columns`` writes their new entries only.
APPEND_COLUMNS: tuple[tuple[str, ...], ...] = (
    ("planner", "stops", "positions"), ("planner", "stops", "orientations"), ("planner", "stops", "sources"),
    ("planner", "stops", "targets"), ("planner", "visited"), ("planner", "explored"), ("step_times",),
    ("frame_times",))


def _at(d: dict, path: tuple[str, ...]):
    for k in path:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def _with(d: dict, path: tuple[str, ...], value) -> dict:
    """A copy of ``d`` with ``value`` at ``path`` (only the dicts on the path are copied)."""
    out = dict(d)
    out[path[0]] = value if len(path) == 1 else _with(d[path[0]], path[1:], value)
    return out


def journal_columns(state: dict, last: dict | None) -> dict:
    """``state`` (a ``planner_state`` payload) with each column of ``APPEND_COLUMNS`` written as
    ``{'keep': k, 'add': tail}``: the first ``k`` entries are those of ``last``, the state
    journalled before (whole, as ``resolve_columns`` rebuilds it).

    Written whole, the stops made online (thousands on a city) and the visited list would be
    written again after every view and the log would grow with the square of the flight. ``k``
    is the common prefix, checked, so a column that changed anywhere is still exact. ``last``
    must not share its lists with live state (``OnlinePlanner.to_dict`` returns copies)."""
    out = state
    for path in APPEND_COLUMNS:
        cur = _at(state, path)
        if cur is None:
            continue
        old = _at(last, path) if last is not None else None
        keep = 0
        if old is not None:
            keep = min(len(old), len(cur))
            if cur[:keep] != old[:keep]:
                keep = next(i for i, (a, b) in enumerate(zip(cur, old)) if a != b)
        out = _with(out, path, {"keep": keep, "add": cur[keep:]})
    return out


def resolve_columns(state: dict, last: dict | None) -> dict:
    """``journal_columns`` undone against ``last``, the previous record's state resolved (None
    for the first record). A state written whole (logs before the columns) passes unchanged."""
    out = state
    for path in APPEND_COLUMNS:
        cur = _at(state, path)
        if not (isinstance(cur, dict) and "keep" in cur):
            continue
        old = _at(last, path) if last is not None else None
        keep = int(cur["keep"])
        if keep and (old is None or len(old) < keep):
            raise RevisitError(f"the log's planner state keeps {keep} entries of {'.'.join(path)} from the record "
                               f"before it, which holds {0 if old is None else len(old)}; the log is damaged")
        out = _with(out, path, (old[:keep] if keep else cur["add"][:0]) + cur["add"])
    return out


def planner_states(records: list[dict]) -> list[dict]:
    """Every ``planner_state`` record of a log (``mission.journal.replay``) made whole again:
    the append-only columns (``resolve_columns``) and the tracker's targets
    (``resolve_targets``) put back, in log order."""
    targets: dict[str, dict] = {}
    out: list[dict] = []
    last = None
    for r in records:
        if r["kind"] == "target":
            targets[r["digest"]] = r["target"]
        elif r["kind"] == "planner_state":
            last = resolve_columns(r, last)
            out.append(dict(last, tracker=resolve_targets(last["tracker"], targets)))
    return out


def resolve_targets(state: dict, targets: dict[str, dict]) -> dict:
    """``journal_targets`` undone: ``targets`` maps digests to the journalled targets.
    A state written whole (logs before the references) passes unchanged."""
    def get(t):
        if t is None or "ref" not in t:
            return t
        if t["ref"] not in targets:
            raise RevisitError(f"the log's planner state names target version {t['ref']}, which no 'target' "
                               "record holds; the log is damaged")
        return targets[t["ref"]]

    return dict(state, current=get(state["current"]), queue=[get(t) for t in state["queue"]],
                done=[get(t) for t in state["done"]])


def target_arrays(t):
    """A tracker's ``perception.track.Target`` as the planner's ``TargetArrays`` (None stays None)."""
    from planning.online import TargetArrays

    if t is None:
        return None
    return TargetArrays(points=t.points, hull_vertices=t.hull_vertices, id=int(t.id), hull_faces=t.hull_faces)


def target_done_fields(ev, current) -> dict:
    """The ``target_done`` record of the planner's ``TargetDone`` ``ev`` for the tracker's
    ``current`` area (the one it closes): also its ``centroid_enu``, by which ``revisit
    replay`` closes the same area (``TargetTracker.finish_nearest``)."""
    return dict(target_id=ev.target_id, views=ev.views, seen_fraction=round(ev.seen_fraction, 4), reason=ev.reason,
                centroid_enu=None if current is None else [round(float(v), 2) for v in current.centroid])


def finish_target(ev, tracker, planner, record) -> None:
    """Algorithm 1's 'target done' (line 'the target is fully explored'), one way for the
    controller and the rehearsal: ``record`` the ``target_done`` record, close the
    tracker's current area, and give the planner the area that follows (or none)."""
    record("target_done", **target_done_fields(ev, tracker.current))
    tracker.finish_current()
    if planner is not None:
        planner.set_target(target_arrays(tracker.current))
