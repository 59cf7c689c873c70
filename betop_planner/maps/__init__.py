"""Map model (lanes, connectors, roadblocks, crosswalks, stop lines), spatial queries, routing."""

from betop_planner.maps.map_model import Crosswalk, Lane, Roadblock, RoadMap, StopLine

__all__ = ["Crosswalk", "Lane", "RoadMap", "Roadblock", "StopLine"]
