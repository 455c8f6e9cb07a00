"""Scene changeability heuristics (paper Sec. 3.2, 4 and 6: Eqs. 3, 4, 6, 7, 8, 9).

Notation: ``vis`` is the ``(N samples, V views)`` sparse matrix of delta(s_i, v_j) (Eq. 2,
``planning.visibility``; for a five-camera rig the columns may be stations and the entries
the number of the station's views that see the sample); ``q (N,)`` is q(s_i) of Eq. 1.

Eq. 3  coverage            cov(s_i) = sum_j delta(s_i, v_j)
Eq. 4  per-view changeability
           f(s_i, v_j) =  omega * q(s_i) * delta(s_i, v_j)   if v_j unvisited
                       = -gamma * delta(s_i, v_j)            if v_j visited
Eq. 6  prior path:  f(s_i, V^o_i) = omega * q(s_i) / |V^o_i|   (V^o_i: the views seeing s_i;
       the paper writes beta * p_i, we read beta as the omega of Eq. 4)
Eq. 7  prior path:  g(v_j) = sum_i f(s_i, V^o_i) * delta(s_i, v_j)     (``vis.T @ f``)

Eqs. 8-9, real-time gain of a candidate v given the visited views V_vis. Read literally,
Eq. 9 sums Eq. 8 over *all* samples, and the visited part sum_i sum_k f(s_i, v_k) is then the
same number for every candidate: it could not rank them. We read the sums over the samples the
candidate sees (the delta(s_i, v) of Eq. 4's first case restricts Eq. 8):

    g(v | V_vis) = sum_{i : delta(s_i, v) = 1} [ omega * q(s_i) - gamma * n_i ],
    n_i = |{v_k in V_vis : delta(s_i, v_k) = 1}|,

i.e. each sample a candidate would see is worth omega * q(s_i), less gamma for every visited
view that already saw it (``vis_candidates.T @ (omega q - gamma n)``). Samples on a detected
change hull (q = 1) dominate prior samples (q <= 0.08) until they have been seen, so the
planner goes where the change is unexplored. Default omega = 3, gamma = 2 (config).

Pure: arrays / sparse matrices in, arrays out.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse


def _as_csr(vis) -> sparse.csr_matrix:
    if not sparse.issparse(vis):
        raise TypeError("vis must be a scipy.sparse matrix (samples x views)")
    return sparse.csr_matrix(vis)


def coverage(vis) -> np.ndarray:
    """Eq. 3: ``(N,)`` number of views seeing each sample."""
    return np.asarray(_as_csr(vis).astype(np.int64).sum(axis=1)).ravel()


def changeability_sv(q: np.ndarray, delta: np.ndarray, visited: bool, omega: float = 3.0, gamma: float = 2.0) -> np.ndarray:
    """Eq. 4: ``(N,)`` f(s_i, v) for one view with visibility column ``delta (N,)``."""
    delta = np.asarray(delta, dtype=np.float64)
    if visited:
        return -gamma * delta
    return omega * np.asarray(q, dtype=np.float64) * delta


def prior_changeability(q: np.ndarray, cover: np.ndarray, omega: float = 3.0) -> np.ndarray:
    """Eq. 6: ``(N,)`` f(s_i, V^o_i) = omega q_i / |V^o_i| (0 for unobserved samples)."""
    q = np.asarray(q, dtype=np.float64)
    cover = np.asarray(cover, dtype=np.float64)
    return np.where(cover > 0, omega * q / np.maximum(cover, 1.0), 0.0)


def prior_importance(vis, f: np.ndarray) -> np.ndarray:
    """Eq. 7: ``(V,)`` g(v_j) = sum_i f(s_i, V^o_i) delta(s_i, v_j)."""
    csr = _as_csr(vis)
    return np.asarray(csr.T.astype(np.float64) @ np.asarray(f, dtype=np.float64)).ravel()


def redundancy(vis, q: np.ndarray, omega: float = 3.0) -> np.ndarray:
    """Sec. 4: r(v_j) = -g(v_j) with all views unvisited."""
    f = prior_changeability(q, coverage(vis), omega)
    return -prior_importance(vis, f)


def realtime_gain(vis_candidates, q: np.ndarray, visited_count: np.ndarray, omega: float = 3.0, gamma: float = 2.0) -> np.ndarray:
    """Eqs. 8-9 (our reading, module docstring): ``(C,)`` g(v | V_vis) for candidate columns
    ``vis_candidates (N, C)``, q ``(N,)`` and ``visited_count (N,)`` = n_i, the number of
    visited views that saw each sample."""
    csr = _as_csr(vis_candidates)
    q = np.asarray(q, dtype=np.float64)
    n = np.asarray(visited_count, dtype=np.float64)
    if q.shape != (csr.shape[0],) or n.shape != q.shape:
        raise ValueError(f"q {q.shape} and visited_count {n.shape} must have one entry per sample ({csr.shape[0]})")
    return np.asarray(csr.T.astype(np.float64) @ (omega * q - gamma * n)).ravel()


def visited_count(vis, visited: np.ndarray) -> np.ndarray:
    """``(N,)`` n_i: how many of the views ``visited`` (column indices or a bool mask) see s_i."""
    csr = sparse.csc_matrix(_as_csr(vis))
    sub = csr[:, np.asarray(visited)]
    return np.asarray(sub.astype(np.int64).sum(axis=1)).ravel()
