"""Mid-flight refutation, the mission's glue (``perception.track.refute_current`` decides,
``planning.online.OnlinePlanner.abandon_target`` acts): after each stop, a change area whose
exploration the flight's own captures contradict is explored no further. The same call runs
in the rehearsal (``mission.rehearsal``) and in a real flight (``mission.controller``)."""

from __future__ import annotations

from typing import Callable


def refute_step(tracker, planner, perception, config, record: Callable[..., object]) -> list:
    """Check the current area once (``config``: ``mission.config.PerceptionConfig``); when it
    is refuted, log a ``target_refuted`` record through ``record(kind, **fields)`` and return
    the planner's ``TargetDone`` events (the caller finishes the area in the tracker and hands
    the planner the next one, as for any finished target); else ``[]``."""
    from perception.track import refute_current

    target = tracker.current
    if target is None or planner.target is None or int(planner.target.id) != int(target.id):
        return []
    conf = refute_current(tracker, perception, config, planner.target_views)
    if conf is None:
        return []
    record("target_refuted", target_id=int(target.id), explore_views=int(planner.target_views), **conf.as_dict())
    return planner.abandon_target("refuted")
