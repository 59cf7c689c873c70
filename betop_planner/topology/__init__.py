"""BeTop labels (agent-agent braids, agent-map) and joint-prediction recombination."""

from betop_planner.topology.agent_map import agent_map_labels
from betop_planner.topology.braids import braid_labels
from betop_planner.topology.joint import (
    JointPrediction,
    gather_joint_trajectories,
    recombine_joint,
    select_interactive_agents,
)

__all__ = [
    "JointPrediction",
    "agent_map_labels",
    "braid_labels",
    "gather_joint_trajectories",
    "recombine_joint",
    "select_interactive_agents",
]
