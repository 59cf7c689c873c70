"""Bird's-eye renders (PNG / GIF) of scenes and simulation runs."""

from __future__ import annotations

from betop_planner.viz.render import (
    EGO_COLOR,
    BirdsEyeRenderer,
    RenderConfig,
    RenderError,
    RenderOverlays,
    render_history_gif,
    render_scene,
)

__all__ = [
    "EGO_COLOR",
    "BirdsEyeRenderer",
    "RenderConfig",
    "RenderError",
    "RenderOverlays",
    "render_history_gif",
    "render_scene",
]
