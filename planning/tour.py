"""Trajectory through the chosen views: a travelling-salesman tour (supplementary B
'Trajectory'), solved with OR-Tools routing.

Costs are Euclidean distances in integer centimetres (``RegisterTransitMatrix``, evaluated in
C++), first solution PATH_CHEAPEST_ARC, then one of two searches (``SEARCHES``,
``planning.tsp_search``):

- ``descent`` (default): GREEDY_DESCENT, OR-Tools' local search run to a local optimum of its
  neighbourhoods (2-opt, or-opt, relocate, exchange, ...). It stops by itself, so the same stops
  give the same tour on any machine and under any load: a rehearsal flown twice flies the same
  path. ``DESCENT_CAP_S`` is only a safety cap (0.5 s for 250 stops on this machine).
- ``guided``: GUIDED_LOCAL_SEARCH for a time limit that grows with the number of stops
  (``time_limit_for``, capped by ``planning.tsp_time_limit_s``). It can find a shorter tour on
  a long budget, but where it stops depends on the clock: on a loaded machine the same stops can
  give another tour, and the whole closed loop then flies differently.

Measured on the prior paths of ``field_configs/demo.yaml`` (2026-12-18): city-632, 129 stops,
descent 7 382 m in 0.10 s, guided 7 322 m in 0.29 s (7 279 m with 5 s); city-900, 249 stops,
descent 13 735 m in 0.51 s, guided 13 735 m in 0.47 s (13 733 m with 5 s).

``closed_tour``: from the take-off (home) point through every stop and back to it (prior path).
``open_path``: from a start point (the drone's current position) through every stop, ending
anywhere (``end=None``) or at a given end point (home) -- the online planner's final tour of
the remaining prior views.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BIG = 10**9  # cm: 'never take this arc'
SEARCHES = ("descent", "guided")
#: seconds: the descent ends at its local optimum long before this (a safety cap only)
DESCENT_CAP_S = 30.0


@dataclass
class Tour:
    """``order (M,)``: indices into the stop array in flying order; ``length`` metres of the
    whole route including the legs from the start and to the end point."""

    order: np.ndarray
    length: float


def time_limit_for(n: int, cap: float) -> float:
    """Seconds of guided local search for ``n`` stops: 0.1 s + 1.5 ms per stop, at most ``cap``."""
    return float(min(cap, 0.1 + 0.0015 * n))


def _route_length(points: np.ndarray) -> float:
    if len(points) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def _check(points: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3 or not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite (M, 3) positions, got shape {arr.shape}")
    return arr


def _check_search(search: str) -> None:
    if search not in SEARCHES:
        raise ValueError(f"tsp search must be one of {', '.join(SEARCHES)}, got {search!r}")


def _solve(cost: np.ndarray, start: int, end: int, time_limit_s: float, search: str = "descent") -> list[int]:
    """Route over nodes 0..n-1 from ``start`` to ``end`` visiting all; returns the node order."""
    from ortools.constraint_solver import pywrapcp, routing_enums_pb2

    n = len(cost)
    manager = pywrapcp.RoutingIndexManager(n, 1, [start], [end])
    routing = pywrapcp.RoutingModel(manager)
    transit = routing.RegisterTransitMatrix(cost.tolist())
    routing.SetArcCostEvaluatorOfAllVehicles(transit)
    params = pywrapcp.DefaultRoutingSearchParameters()
    params.first_solution_strategy = routing_enums_pb2.FirstSolutionStrategy.PATH_CHEAPEST_ARC
    meta = routing_enums_pb2.LocalSearchMetaheuristic
    if search == "descent":
        params.local_search_metaheuristic = meta.GREEDY_DESCENT
        params.time_limit.FromMilliseconds(int(DESCENT_CAP_S * 1000))
    else:
        params.local_search_metaheuristic = meta.GUIDED_LOCAL_SEARCH
        params.time_limit.FromMilliseconds(max(1, int(round(time_limit_s * 1000))))
    solution = routing.SolveWithParameters(params)
    if solution is None:
        raise RuntimeError("OR-Tools found no tour")
    order = []
    index = routing.Start(0)
    while not routing.IsEnd(index):
        order.append(manager.IndexToNode(index))
        index = solution.Value(routing.NextVar(index))
    order.append(manager.IndexToNode(index))
    return order


def _cost_cm(points: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=-1)
    return np.rint(d * 100.0).astype(np.int64)


def closed_tour(stops: np.ndarray, home: np.ndarray, time_limit_s: float = 2.0, search: str = "descent") -> Tour:
    """Tour home -> every stop ``(M, 3)`` once -> home. ``time_limit_s``: the ``guided``
    search's cap (``search``: ``SEARCHES``)."""
    _check_search(search)
    stops = _check(stops, "stops")
    home = _check(np.asarray(home).reshape(1, 3), "home")[0]
    m = len(stops)
    if m == 0:
        return Tour(np.zeros(0, np.int64), 0.0)
    if m <= 2:
        order = np.arange(m)
    else:
        pts = np.vstack([home, stops])
        route = _solve(_cost_cm(pts), 0, 0, time_limit_for(m, time_limit_s), search)
        order = np.array([i - 1 for i in route if i != 0], np.int64)
    return Tour(order, _route_length(np.vstack([home, stops[order], home])))


def open_path(stops: np.ndarray, start: np.ndarray, end: np.ndarray | None = None, time_limit_s: float = 2.0,
              search: str = "descent") -> Tour:
    """Path start -> every stop ``(M, 3)`` once -> ``end`` (or ending at the last stop when
    ``end`` is None); ``time_limit_s`` and ``search`` as in ``closed_tour``."""
    _check_search(search)
    stops = _check(stops, "stops")
    start = _check(np.asarray(start).reshape(1, 3), "start")[0]
    m = len(stops)
    tail = [] if end is None else [_check(np.asarray(end).reshape(1, 3), "end")[0]]
    if m == 0:
        return Tour(np.zeros(0, np.int64), _route_length(np.vstack([start, *tail])))
    if m == 1:
        order = np.zeros(1, np.int64)
    else:
        pts = np.vstack([start, stops])
        cost = _cost_cm(pts)
        n = m + 1
        # node n: the end -- the given point, or a free 'anywhere' node (0 cost into it)
        full = np.zeros((n + 1, n + 1), np.int64)
        full[:n, :n] = cost
        if end is None:
            full[:n, n] = 0
        else:
            e = tail[0]
            full[:n, n] = np.rint(np.linalg.norm(pts - e, axis=1) * 100.0).astype(np.int64)
        full[n, :] = BIG
        full[0, n] = BIG  # the end may not follow the start directly while stops remain
        route = _solve(full, 0, n, time_limit_for(m, time_limit_s), search)
        order = np.array([i - 1 for i in route if 0 < i < n], np.int64)
    return Tour(order, _route_length(np.vstack([start, stops[order], *tail])))
