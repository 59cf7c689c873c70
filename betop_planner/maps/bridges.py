"""Bridge connectors: a core map as nuPlan's lane graph has to see it.

nuPlan's maps link lanes only through lane connectors. Where a core map links a lane directly to a
lane (a straight road cut into segments), the nuPlan adapter's maps DB turns the last
:data:`BRIDGE_LENGTH` metres of the predecessor into a *bridge* connector inside a bridge roadblock
connector. Most metrics do not see the cut, but nuPlan's per-frame progress along the expert route
does: it adds what is left of a roadblock's baseline whenever ego leaves that roadblock, so a path
that crosses a roadblock boundary against the baseline direction (passing a parked car in the
oncoming lane) or leaves a roadblock sideways counts the bridge's roadblock and the shorter
predecessor. The core progress metric therefore runs on :func:`bridged_map`, the same cut made in
core terms, and the maps DB builds its layers from :func:`split_direct_links`, so both cut alike.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import numpy as np
from shapely.geometry import LineString, Point
from shapely.ops import substring

from betop_planner.maps.map_model import Lane, MapError, Roadblock, RoadMap

# [m] tail of a lane turned into a bridge connector (capped at half the lane). It must be longer than
# one 0.1 s step of travel (5 m: up to 50 m/s): nuPlan's route extraction follows ego lane by lane
# from sample to sample, and a sample that jumps over a connector loses its length from the
# progress metric and counts as leaving the connected route.
BRIDGE_LENGTH = 5.0
BRIDGE_SUFFIX = "__bridge__"


@dataclass(frozen=True)
class DirectLinkSplit:
    """The lanes of a core map with every direct lane -> lane link cut into a bridge connector.

    :param lanes: every original lane id -> the lane, predecessors cut to their head (their direct
        successors dropped; links are not rewired, the maps DB derives them from the bridges).
    :param bridge_lanes: bridge connector id -> the connector (the predecessor's tail).
    :param bridge_links: bridge connector id -> (from lane, to lane).
    :param bridges: (from roadblock, to roadblock) -> bridge roadblock connector id.
    :param bridge_members: bridge roadblock connector id -> its bridge connector ids.
    """

    lanes: Dict[str, Lane]
    bridge_lanes: Dict[str, Lane]
    bridge_links: Dict[str, Tuple[str, str]]
    bridges: Dict[Tuple[str, str], str]
    bridge_members: Dict[str, List[str]]


def split_line(line: np.ndarray, cut: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Cut a polyline at the projection of a point. :return: ([P1, 2] head, [P2, 2] tail), sharing the cut point."""
    ls = LineString(line)
    s = ls.project(Point(cut))
    s = min(max(s, 1e-3), ls.length - 1e-3)
    head = np.asarray(substring(ls, 0.0, s).coords)
    tail = np.asarray(substring(ls, s, ls.length).coords)
    return head, tail


def split_direct_links(road_map: RoadMap) -> DirectLinkSplit:
    """Cut each lane that links directly to a lane: its tail becomes one bridge connector per direct
    successor, in a bridge roadblock connector per (from, to) roadblock pair.

    :param road_map: the core map.
    :return: the split (``lanes`` is the map's lanes when nothing links directly).
    :raises MapError: a connector linking directly to a connector (nuPlan has no such edge).
    """
    lanes: Dict[str, Lane] = dict(road_map.lanes)
    out = DirectLinkSplit(lanes, {}, {}, {}, {})
    for lane in road_map.lanes.values():
        direct = [s for s in lane.successors if road_map.lanes[s].is_connector == lane.is_connector]
        if not direct:
            continue
        if lane.is_connector:
            raise MapError(f"lane connector '{lane.id}' links directly to connector(s) {direct}: nuPlan's schema has no connector-to-connector edges")
        cut_s = lane.length - min(BRIDGE_LENGTH, lane.length / 2.0)
        cut = np.asarray(LineString(lane.centerline).interpolate(cut_s).coords[0])
        head_c, tail_c = split_line(lane.centerline, cut)
        head_l, tail_l = split_line(lane.left_boundary, cut)
        head_r, tail_r = split_line(lane.right_boundary, cut)
        lanes[lane.id] = Lane(
            lane.id,
            lane.roadblock_id,
            head_c,
            head_l,
            head_r,
            lane.speed_limit,
            lane.predecessors,
            tuple(s for s in lane.successors if s not in direct),
            False,
            lane.left_neighbor,
            lane.right_neighbor,
        )
        for succ in direct:
            rb_pair = (lane.roadblock_id, road_map.lanes[succ].roadblock_id)
            rbc_id = out.bridges.setdefault(rb_pair, f"{rb_pair[0]}{BRIDGE_SUFFIX}{rb_pair[1]}")
            bid = f"{lane.id}{BRIDGE_SUFFIX}{succ}"
            out.bridge_lanes[bid] = Lane(bid, rbc_id, tail_c, tail_l, tail_r, lane.speed_limit, is_connector=True)
            out.bridge_links[bid] = (lane.id, succ)
            out.bridge_members.setdefault(rbc_id, []).append(bid)
    return out


def _bridged(road_map: RoadMap) -> RoadMap:
    split = split_direct_links(road_map)
    if not split.bridge_lanes:
        return road_map
    # rewire: predecessor head -> bridge -> successor, as the maps DB's connectors link them
    succ_of: Dict[str, List[str]] = {lid: list(ln.successors) for lid, ln in split.lanes.items()}
    pred_of: Dict[str, List[str]] = {lid: list(ln.predecessors) for lid, ln in split.lanes.items()}
    for bid, (src, dst) in split.bridge_links.items():
        succ_of[src].append(bid)
        pred_of[dst] = [bid if p == src else p for p in pred_of[dst]]
    lanes = [
        Lane(
            ln.id,
            ln.roadblock_id,
            ln.centerline,
            ln.left_boundary,
            ln.right_boundary,
            ln.speed_limit,
            tuple(pred_of[ln.id]),
            tuple(succ_of[ln.id]),
            ln.is_connector,
            ln.left_neighbor,
            ln.right_neighbor,
            ln.has_traffic_light,
        )
        for ln in split.lanes.values()
    ]
    lanes += [
        Lane(
            b.id,
            b.roadblock_id,
            b.centerline,
            b.left_boundary,
            b.right_boundary,
            b.speed_limit,
            (split.bridge_links[b.id][0],),
            (split.bridge_links[b.id][1],),
            True,
        )
        for b in split.bridge_lanes.values()
    ]
    cut_rbs = {split.lanes[src].roadblock_id for src, _ in split.bridge_links.values()}
    # a cut roadblock's outline is the union of its cut lanes (None), as the maps DB's lane groups are
    roadblocks = [
        Roadblock(rb.id, rb.lane_ids, rb.is_connector, rb.predecessors, rb.successors, None if rb.id in cut_rbs else rb.polygon)
        for rb in road_map.roadblocks.values()
    ]
    roadblocks += [Roadblock(rbc_id, tuple(split.bridge_members[rbc_id]), True, (a,), (b,)) for (a, b), rbc_id in split.bridges.items()]
    return RoadMap(road_map.name, lanes, roadblocks, road_map.crosswalks.values(), road_map.stop_lines.values(), drivable_buffer=0.0)


_CACHE: "weakref.WeakKeyDictionary[RoadMap, Optional[RoadMap]]" = weakref.WeakKeyDictionary()


def bridged_map(road_map: RoadMap) -> RoadMap:
    """The core map with the maps DB's bridge connectors in it: what nuPlan's route and progress
    computations see of it. Only lanes, roadblocks and their links are meant to be read from it
    (its drivable area is the unbuffered lane union).

    :param road_map: the core map.
    :return: the bridged map (``road_map`` itself when no lane links directly to a lane), cached per map.
    """
    if road_map not in _CACHE:
        out = _bridged(road_map)
        # None for "the map itself": a cached value must not hold its weak key alive
        _CACHE[road_map] = None if out is road_map else out
    return _CACHE[road_map] or road_map


__all__ = ["BRIDGE_LENGTH", "BRIDGE_SUFFIX", "DirectLinkSplit", "bridged_map", "split_direct_links", "split_line"]
