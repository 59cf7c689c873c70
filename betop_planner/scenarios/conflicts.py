"""Conflict zones between two reference paths: where actors on them would touch.

A *cross* zone is where the paths intersect at an angle (intersections, crosswalks); a *merge*
zone is where two paths coming from different places converge and then run together (on-ramps,
two turns into the same exit lane). Paths that start together (same lane, or a lane and its
diverging connectors) have no zone: following there is handled by car following.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List

import numpy as np

from betop_planner.common.geometry import wrap_angle
from betop_planner.scenarios.paths import ActorPath, project_onto_samples

ALIGNED_ANGLE = 0.6  # [rad] below this heading difference paths run together
SHARED_START = 1.5  # [m] a near run starting this close to a path start means the paths share it
COINCIDE_DISTANCE = 0.5  # [m] paths closer than this have fully merged
COARSE_STRIDE = 4


@dataclass(frozen=True)
class ConflictZone:
    """Where two paths conflict, in stations of each.

    :param kind: 'cross' or 'merge'.
    :param start_a: [m] zone entry on the first path.
    :param end_a: [m] zone exit on the first path (for a merge: where the paths coincide).
    :param start_b: [m] zone entry on the second path.
    :param end_b: [m] zone exit on the second path.
    """

    kind: str
    start_a: float
    end_a: float
    start_b: float
    end_b: float

    def swapped(self) -> "ConflictZone":
        """:return: the same zone seen from the second path."""
        return ConflictZone(self.kind, self.start_b, self.end_b, self.start_a, self.end_a)


def find_conflicts(path_a: ActorPath, path_b: ActorPath, threshold: float) -> List[ConflictZone]:
    """Conflict zones between two paths.

    :param path_a: first path.
    :param path_b: second path.
    :param threshold: [m] centre-line distance under which actors touch (half widths summed + margin).
    :return: zones in order along path_a.
    """
    if path_a.key == path_b.key:
        return []
    pa, pb = path_a.points, path_b.points
    coarse_a, coarse_b = pa[::COARSE_STRIDE], pb[::COARSE_STRIDE]
    d2 = ((coarse_a[:, None, :] - coarse_b[None, :, :]) ** 2).sum(-1)  # [Pa', Pb']
    dh = np.abs(wrap_angle(path_a.headings[::COARSE_STRIDE][:, None] - path_b.headings[::COARSE_STRIDE][None, :]))
    # opposite-direction neighbours never conflict: leave them out before the fine search
    close = (d2 < (threshold + COARSE_STRIDE * 1.5) ** 2) & (dh < np.pi - ALIGNED_ANGLE)
    if not close.any():
        return []
    candidate = np.zeros(len(pa), dtype=bool)
    for k in np.flatnonzero(close.any(1)):
        candidate[max(0, (k - 1) * COARSE_STRIDE) : (k + 2) * COARSE_STRIDE] = True
    idx = np.flatnonzero(candidate)
    # each candidate sample searches the stretch of path_b around its nearest coarse sample
    nearest = np.argmin(d2, axis=1)[np.minimum(idx // COARSE_STRIDE, len(coarse_a) - 1)] * COARSE_STRIDE
    win = np.clip(nearest[:, None] + np.arange(-3 * COARSE_STRIDE, 3 * COARSE_STRIDE + 1)[None, :], 0, len(pb) - 1)
    station_b, lateral, heading_b, _ = project_onto_samples(pb[win], path_b.headings[win], path_b.stations[win], pa[idx][:, None, :])
    station_b, lateral, heading_b = station_b[:, 0], lateral[:, 0], heading_b[:, 0]
    near = np.abs(lateral) < threshold
    zones: List[ConflictZone] = []
    # runs of consecutive near samples
    run_ids = np.flatnonzero(near)
    if len(run_ids) == 0:
        return []
    breaks = np.flatnonzero(np.diff(idx[run_ids]) > 1)
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks, [len(run_ids) - 1]])
    merged_once = False
    for r0, r1 in zip(starts, ends):
        sel = run_ids[r0 : r1 + 1]
        a0, a1 = path_a.stations[idx[sel[0]]], path_a.stations[idx[sel[-1]]]
        sb = station_b[sel]
        if a0 < SHARED_START or sb.min() < SHARED_START:
            continue  # the run touches a path start: shared lane (following or diverging)
        dh = np.abs(wrap_angle(path_a.headings[idx[sel]] - heading_b[sel]))
        closest = int(np.argmin(np.abs(lateral[sel])))
        if dh[closest] > np.pi - ALIGNED_ANGLE:
            continue  # opposite directions side by side
        if dh[-1] < ALIGNED_ANGLE and not merged_once and a1 - a0 > 3.0:
            # the paths end up running together: a merge, fully joined where they coincide
            merged_once = True
            coincide = np.flatnonzero(np.abs(lateral[sel]) < COINCIDE_DISTANCE)
            k = sel[coincide[0]] if len(coincide) else sel[-1]
            zones.append(ConflictZone("merge", float(a0), float(path_a.stations[idx[k]]), float(sb[0]), float(station_b[k])))
        elif dh[closest] >= ALIGNED_ANGLE:
            zones.append(ConflictZone("cross", float(a0), float(a1), float(sb.min()), float(sb.max())))
    return zones
