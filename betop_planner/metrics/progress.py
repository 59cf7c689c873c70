"""``ego_progress_along_expert_route`` and ``ego_is_making_progress``.

Source: ``nuplan/planning/metrics/evaluation_metrics/common/ego_progress_along_expert_route.py``
(``PerFrameProgressAlongRouteComputer``, ``EgoProgressAlongExpertRouteStatistics.compute``),
``ego_is_making_progress.py``, ``utils/route_extractor.py`` (``get_route``,
``get_route_simplified``, ``get_route_baseline_roadblock_linkedlist``) and the configs
``low_level/ego_progress_along_expert_route_statistics.yaml`` (``score_progress_threshold`` 2 m)
and ``high_level/ego_is_making_progress_statistics.yaml`` (``min_progress_threshold`` 0.2).

The expert's centre poses give its driven route; consecutive distinct roadblocks along it, each
with the baseline of the first lane the expert was assigned in it, form the reference. Ego's and
the expert's progress are accumulated along those baselines frame by frame (including baselines
of roadblocks skipped between two frames). The ratio is
``min(1, max(ego, 2) / max(expert, 2))``, 0 when ego went more than 2 m backwards, and 1 when the
expert was never on a lane. ``ego_is_making_progress`` is ``ratio >= 0.2``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Tuple

import numpy as np
import shapely

from betop_planner.common.geometry import arc_length
from betop_planner.metrics.route import MapQueries


@dataclass(frozen=True)
class ProgressConfig:
    """:param score_progress_threshold: [m] progress floor of the ratio. :param min_progress_threshold: making-progress ratio."""

    score_progress_threshold: float = 2.0
    min_progress_threshold: float = 0.2


@dataclass(frozen=True)
class RouteBlock:
    """One reference roadblock of the expert route. :param roadblock_id: id. :param baseline: lane index of its baseline."""

    roadblock_id: str
    baseline: int


def expert_route_blocks(queries: MapQueries, expert_centers: np.ndarray) -> List[RouteBlock]:
    """``get_route_baseline_roadblock_linkedlist`` over the expert's simplified route.

    :param queries: map lookups.
    :param expert_centers: [T, 2] expert centre positions.
    :return: reference roadblocks in driving order (empty if the expert was never on a lane).
    """
    simplified = queries.simplified(queries.driven_route(expert_centers))
    blocks: List[RouteBlock] = []
    prev = None
    for objs in simplified:
        rb = queries.roadblock_of[objs[0]]
        if rb != prev:
            prev = rb
            blocks.append(RouteBlock(rb, objs[0]))
    return blocks


class _ProgressComputer:
    """nuPlan's ``PerFrameProgressAlongRouteComputer`` over precomputed projections and containment."""

    def __init__(self, queries: MapQueries, blocks: List[RouteBlock], points: np.ndarray) -> None:
        self.q = queries
        self.blocks = blocks
        pts = np.asarray(points, dtype=np.float64)
        lines = [queries.centerlines[b.baseline] for b in blocks]
        polys = [queries.roadblock_polygons[b.roadblock_id] for b in blocks]
        self.inside = np.stack([shapely.contains_xy(poly, pts[:, 0], pts[:, 1]) for poly in polys])  # [B, S]
        # [B, S] arc length on each reference baseline, needed only where the pose is inside that
        # roadblock (and for the first pose on the first baseline)
        need = self.inside.copy()
        need[0, 0] = True
        self.proj: np.ndarray = np.zeros(need.shape)  # annotated: the stubs give zeros of an unknown-length shape a 0-d one
        b_idx, s_idx = np.nonzero(need)
        lanes = np.array([b.baseline for b in blocks], dtype=np.int64)
        self.proj[b_idx, s_idx] = queries.locate(lanes[b_idx], pts[s_idx])
        self.length = np.array([arc_length(line)[-1] for line in lines])
        self.first = [line[0] for line in lines]
        self.last = [line[-1] for line in lines]

    def _locate(self, block: int, point: np.ndarray) -> float:
        return float(self.q.locate(np.array([self.blocks[block].baseline]), point[None])[0])

    def __call__(self) -> np.ndarray:
        num = self.proj.shape[1]
        progress = np.zeros(num)
        curr = 0
        prev_dist = float(self.proj[0, 0])
        for s in range(1, num):
            if self.inside[curr, s]:
                progress[s] = self.proj[curr, s] - prev_dist
                prev_dist = float(self.proj[curr, s])
                continue
            # multi-block progress: walk the next blocks until one contains the pose
            skipped_progress = 0.0
            nxt = curr + 1
            skipped = None
            while nxt < len(self.blocks):
                if self.inside[nxt, s]:
                    in_prev = self.length[curr] - prev_dist
                    prev_last = self.last[curr]
                    curr = nxt
                    dist = float(self.proj[curr, s])
                    progress[s] = in_prev + dist - self._locate(curr, prev_last) + skipped_progress
                    prev_dist = dist
                    break
                if nxt + 1 >= len(self.blocks):
                    break
                # nxt is skipped: count its baseline between the previous end and the following start
                prev_end = self.last[skipped] if skipped is not None else self.last[curr]
                skipped = nxt
                start = self._locate(skipped, prev_end)
                nxt += 1
                skipped_progress += self._locate(skipped, self.first[nxt]) - start
        return progress


def progress_ratio(
    queries: MapQueries, ego_centers: np.ndarray, expert_centers: np.ndarray, config: ProgressConfig = ProgressConfig()
) -> Tuple[float, float, float]:
    """Ego-to-expert progress ratio along the expert route.

    :param queries: map lookups.
    :param ego_centers: [S, 2] ego centre positions (metric samples).
    :param expert_centers: [T, 2] expert centre positions (the whole scenario).
    :param config: thresholds.
    :return: (ratio, ego progress [m], expert progress [m]).
    """
    blocks = expert_route_blocks(queries, expert_centers)
    if not blocks:
        return 1.0, 0.0, 0.0
    ego = float(np.sum(_ProgressComputer(queries, blocks, ego_centers)()))
    expert = float(np.sum(_ProgressComputer(queries, blocks, expert_centers)()))
    thr = config.score_progress_threshold
    if ego < -thr:
        return 0.0, ego, expert
    return float(min(1.0, max(ego, thr) / max(expert, thr))), ego, expert


def is_making_progress(ratio: float, config: ProgressConfig = ProgressConfig()) -> float:
    """:param ratio: ego_progress_along_expert_route. :param config: threshold. :return: 1.0 if ratio >= 0.2 else 0.0."""
    return float(ratio >= config.min_progress_threshold)
