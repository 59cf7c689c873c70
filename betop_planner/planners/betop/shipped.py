"""Where BeTop checkpoints come from: a path the user gives, or the model shipped in the package.

Torch-free, so planner configs can name the default without importing the network.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Union

#: the checkpoint value that names the model shipped inside the package
SHIPPED = "shipped"
#: the shipped model (0.6.0: trained with 0.5.0's mechanisms on the synthetic train suites; its model card lies beside it)
SHIPPED_CHECKPOINT = Path(__file__).resolve().parents[2] / "checkpoints" / "betop_synthetic_small_0_6.pt"


class CheckpointNotFoundError(ValueError):
    """No checkpoint was named, or the named file does not exist."""


def resolve_checkpoint(checkpoint: Optional[Union[str, Path]]) -> Path:
    """:param checkpoint: a checkpoint file, or ``"shipped"`` for the one inside the package.
    :return: the existing file.
    :raises CheckpointNotFoundError: no checkpoint named, or the file does not exist."""
    if checkpoint is None:
        raise CheckpointNotFoundError(
            f"a BeTop planner needs a 'checkpoint': a BeTopNet checkpoint file from `betop train`, or "
            f"'{SHIPPED}' for the one shipped in the package ({SHIPPED_CHECKPOINT})"
        )
    shipped = str(checkpoint) == SHIPPED
    path = SHIPPED_CHECKPOINT if shipped else Path(checkpoint)
    if not path.is_file():
        what = "the shipped checkpoint" if shipped else "checkpoint"
        raise CheckpointNotFoundError(f"{what} {path} does not exist")
    return path
