"""Dataclasses from config overrides: the one check that a config names only real fields."""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping


class WiringError(ValueError):
    """A config names a model / loss / spec field that does not exist."""


def dataclass_from(cls: type, overrides: Mapping[str, Any], what: str) -> Any:
    """Build a dataclass from config overrides, naming unknown fields instead of a TypeError.

    :param cls: the dataclass.
    :param overrides: field values.
    :param what: the config node, for the message.
    :return: the instance.
    """
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise WiringError(f"{what}: unknown field(s) {unknown}; valid fields: {sorted(names)}")
    return cls(**dict(overrides))
