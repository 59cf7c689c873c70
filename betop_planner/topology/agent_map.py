"""BeTop agent-map topology: which map polylines an agent's future occupies.

``topo_map[a, p] = 1`` when, at some valid future step of agent ``a``, polyline ``p`` is the
polyline nearest to the agent (point-to-segment distance over the polyline's valid points) and
that distance is at most ``distance_bound`` (default 3 m, as the authors).

Ties between equally near polylines (consecutive pieces of one lane share an end point) go to the
lower polyline index; distances are compared at ``DISTANCE_RESOLUTION`` so rounding never decides
a tie, which keeps the label deterministic given the feature ordering and invariant to rigid
motions of the scene. The authors measure the distance to the polyline's sample points; this
module measures it to the segments between consecutive valid points (with points ~1 m apart the
point distance overstates it by up to ~0.05 m at 3 m, and by half the spacing for sparse
polylines), and a polyline with a single valid point counts as that point.
"""

from __future__ import annotations

import numpy as np

DEFAULT_DISTANCE_BOUND = 3.0  # [m] the authors' agent-to-polyline bound
DISTANCE_RESOLUTION = 1e-6  # [m] nearest-polyline distances are compared at this resolution


def _point_segment_distance(px: np.ndarray, py: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distances from points to the segments between consecutive polyline points.

    Works on x / y components: numpy reduces a trailing length-2 axis slowly.

    :param px: [K, 1] point x. :param py: [K, 1] point y.
    :param poly: [K, Q, 2] one polyline per point.
    :return: [K, Q-1] distances.
    """
    ax, ay = poly[:, :-1, 0], poly[:, :-1, 1]
    dx, dy = poly[:, 1:, 0] - ax, poly[:, 1:, 1] - ay
    rx, ry = px - ax, py - ay
    t = np.clip((rx * dx + ry * dy) / np.maximum(dx * dx + dy * dy, 1e-12), 0.0, 1.0)
    ex, ey = rx - t * dx, ry - t * dy
    return np.sqrt(ex * ex + ey * ey)


def agent_map_labels(
    futures: np.ndarray,
    valid: np.ndarray,
    polylines: np.ndarray,
    polyline_mask: np.ndarray,
    distance_bound: float = DEFAULT_DISTANCE_BOUND,
) -> np.ndarray:
    """Agent-map topology labels.

    :param futures: [B, A, T, 2] future positions (same frame as the polylines).
    :param valid: [B, A, T] bool; non-finite samples are treated as invalid.
    :param polylines: [B, P, Q, 2] polyline points.
    :param polyline_mask: [B, P, Q] bool, valid points.
    :param distance_bound: [m] the nearest polyline counts only within this distance.
    :return: [B, A, P] bool.
    """
    futures = np.asarray(futures, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    polylines = np.asarray(polylines, dtype=np.float64)
    polyline_mask = np.asarray(polyline_mask, dtype=bool)
    if futures.ndim != 4 or futures.shape[-1] != 2:
        raise ValueError(f"futures must be [B, A, T, 2], got {futures.shape}")
    if valid.shape != futures.shape[:3]:
        raise ValueError(f"valid must be {futures.shape[:3]}, got {valid.shape}")
    if polylines.ndim != 4 or polylines.shape[-1] != 2 or polylines.shape[0] != futures.shape[0]:
        raise ValueError(f"polylines must be [B={futures.shape[0]}, P, Q, 2], got {polylines.shape}")
    if polyline_mask.shape != polylines.shape[:3]:
        raise ValueError(f"polyline_mask must be {polylines.shape[:3]}, got {polyline_mask.shape}")
    if not distance_bound > 0:
        raise ValueError(f"distance_bound must be positive, got {distance_bound}")
    b, a, _, _ = futures.shape
    p, q = polylines.shape[1:3]
    out = np.zeros((b, a, p), dtype=bool)
    valid = valid & np.isfinite(futures[..., 0]) & np.isfinite(futures[..., 1])
    polyline_mask = polyline_mask & np.isfinite(polylines[..., 0]) & np.isfinite(polylines[..., 1])
    bound2 = distance_bound * distance_bound
    for k in range(b):
        agent_of, step_of = np.nonzero(valid[k])  # the scene's valid samples
        polys = np.nonzero(polyline_mask[k].any(-1))[0]  # polylines with a valid point
        if len(agent_of) == 0 or len(polys) == 0:
            continue
        px, py = futures[k, agent_of, step_of, 0], futures[k, agent_of, step_of, 1]  # [N]
        mask = polyline_mask[k, polys]  # [P', Q]
        poly = polylines[k, polys]  # [P', Q, 2]
        # bounding boxes of valid points; a polyline whose box is farther than the bound can
        # never be the nearest polyline within the bound, so only boxes within it are measured
        lo_x = np.where(mask, poly[..., 0], np.inf).min(-1)
        hi_x = np.where(mask, poly[..., 0], -np.inf).max(-1)
        lo_y = np.where(mask, poly[..., 1], np.inf).min(-1)
        hi_y = np.where(mask, poly[..., 1], -np.inf).max(-1)
        gx = np.maximum(np.maximum(lo_x[None] - px[:, None], px[:, None] - hi_x[None]), 0.0)  # [N, P']
        gy = np.maximum(np.maximum(lo_y[None] - py[:, None], py[:, None] - hi_y[None]), 0.0)
        sample, cand = np.nonzero(gx * gx + gy * gy <= bound2)  # [K] candidate pairs, row-major
        if len(sample) == 0:
            continue
        spx, spy = px[sample, None], py[sample, None]  # [K, 1]
        cpoly, cmask = poly[cand], mask[cand]  # [K, Q, 2], [K, Q]
        dist_seg = np.where(cmask[:, :-1] & cmask[:, 1:], _point_segment_distance(spx, spy, cpoly), np.inf)
        ex, ey = spx - cpoly[..., 0], spy - cpoly[..., 1]
        dist_pt = np.where(cmask, np.sqrt(ex * ex + ey * ey), np.inf)  # isolated points count too
        dist = np.minimum(dist_seg.min(-1, initial=np.inf), dist_pt.min(-1))  # [K]
        # nearest candidate per sample; lexsort keeps ties on the lower polyline index
        order = np.lexsort((cand, np.rint(dist / DISTANCE_RESOLUTION), sample))
        first = np.ones(len(order), dtype=bool)
        first[1:] = sample[order][1:] != sample[order][:-1]
        best = order[first]
        hit = dist[best] <= distance_bound
        out[k, agent_of[sample[best[hit]]], polys[cand[best[hit]]]] = True
    return out
