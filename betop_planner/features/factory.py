"""The feature spec and sample builder as a config names them (used by every cache source)."""

from __future__ import annotations

import functools
from typing import Any, Mapping, Optional

from betop_planner.common.overrides import dataclass_from
from betop_planner.features.spec import FeatureSpec

BUILDER_ID = "betop_planner.features.builder.build_sample"


def feature_spec(overrides: Optional[Mapping[str, Any]] = None) -> FeatureSpec:
    """:param overrides: FeatureSpec fields to change. :return: the spec."""
    return dataclass_from(FeatureSpec, dict(overrides or {}), "spec")


def sample_builder(spec: FeatureSpec):
    """:param spec: sizes. :return: picklable ``(log, iteration) -> sample`` calling the real builder."""
    from betop_planner.features.builder import build_sample

    return functools.partial(build_sample, spec=spec)
