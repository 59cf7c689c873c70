"""The planners' options in Hydra's ConfigStore, generated from their config dataclasses (torch-free).

The planner YAMLs, core (``config/planner``) and nuPlan (``config/nuplan/planner``), select one of
these nodes in their defaults list and write no field themselves, so each default lives in its
dataclass alone and every field is overridden without a ``+`` (``planner.params.cost.lambda_m=0.3``;
in nuPlan ``planner.betop.cost.lambda_m=0.3``). The nodes are plain mappings: OmegaConf makes a
frozen dataclass read-only, so overrides could not set it; the values are checked by type when the
planner is built (``common/overrides.py``) and by each field's rule (``common/checked_fields.py``).
"""

from __future__ import annotations

from typing import Any, Dict

from betop_planner.planners.betop.config import BeTopMotionModelConfig, config_node, preset_config
from betop_planner.planners.pdm.pdm_closed import PDMClosedConfig

#: the ConfigStore group of the planners' option nodes
GROUP = "planner_options"


def planner_option_nodes() -> Dict[str, Dict[str, Any]]:
    """:return: planner name -> its options with their defaults (nested configs as mappings)."""
    return {
        "betop": config_node(preset_config("betop")),
        "betop_network": config_node(preset_config("betop_network")),
        "betop_pdm": {**config_node(BeTopMotionModelConfig()), **config_node(PDMClosedConfig())},
        "pdm_closed": config_node(PDMClosedConfig()),
    }


def register_planner_options() -> None:
    """Store every planner's option node under :data:`GROUP` (idempotent)."""
    from hydra.core.config_store import ConfigStore

    store = ConfigStore.instance()
    for name, node in planner_option_nodes().items():
        store.store(group=GROUP, name=name, node=node)
