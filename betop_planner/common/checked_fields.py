"""Config fields that carry their own rule: a frozen dataclass states each field's check where it
states its default, and one ``__post_init__`` (:class:`CheckedConfig`) applies them all.

Why: a rule written beside its field cannot drift from it (a hand-written ``__post_init__`` list of
names did, and missed new fields); the one-line error names the config's owner, the field and the
value. Values arrive already coerced to the declared types (``common/overrides.py``) from configs;
code that builds a config directly gets the same checks.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar, Optional, Tuple, Type

#: the metadata key of a field's rule
RULE_KEY = "rule"


@dataclass(frozen=True)
class Rule:
    """What a field's value must be.

    :param kind: "int" (an integer), "number" (a finite number), "choice" (one of ``choices``) or
        "flag" (a bool; a string such as "no" would read as true).
    :param minimum: the smallest allowed value ("int", "number").
    :param strict: the value must exceed ``minimum`` (not equal it).
    :param choices: the allowed values ("choice").
    :param optional: None is allowed too.
    """

    kind: str
    minimum: Optional[float] = None
    strict: bool = False
    choices: Tuple[Any, ...] = ()
    optional: bool = False

    def problem(self, value: Any) -> Optional[str]:
        """:param value: a field's value. :return: what is wrong with it ("must be ..."), or None."""
        if value is None:
            return None if self.optional else f"must be {self.describe()}"
        if self.kind == "flag":
            return None if isinstance(value, bool) or type(value).__name__ == "bool_" else "must be true or false"
        if self.kind == "choice":
            return None if value in self.choices else f"must be one of {self.choices}"
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(float(value)):
            return f"must be {self.describe()}"
        if self.kind == "int" and int(value) != value:
            return f"must be {self.describe()}"
        if self.minimum is not None and (value <= self.minimum if self.strict else value < self.minimum):
            return f"must be {self.describe()}"
        return None

    def describe(self) -> str:
        """:return: the rule in words ("a positive integer", "a number >= 0 or None")."""
        if self.kind == "flag":
            text = "true or false"
        elif self.kind == "choice":
            text = f"one of {self.choices}"
        else:
            noun = "integer" if self.kind == "int" else "number"
            if self.minimum == 0 and self.strict:
                text = f"a positive {noun}"
            elif self.minimum == 1 and self.kind == "int" and not self.strict:
                text = "a positive integer"
            elif self.minimum == 0:
                text = f"a non-negative {noun}"
            elif self.minimum is not None:
                article = "an" if noun == "integer" else "a"
                text = f"{article} {noun} {'>' if self.strict else '>='} {self.minimum:g}"
            else:
                text = f"a finite {noun}"
        return f"{text} or None" if self.optional else text


def _field(default: Any, rule: Rule) -> Any:
    return dataclasses.field(default=default, metadata={RULE_KEY: rule})


def integer(default: Optional[int], minimum: int = 1, optional: bool = False) -> Any:
    """:return: a field holding an integer >= ``minimum`` (None too with ``optional``)."""
    return _field(default, Rule("int", minimum, optional=optional))


def number(default: Optional[float], minimum: float = 0.0, strict: bool = False, optional: bool = False) -> Any:
    """:return: a field holding a finite number >= ``minimum`` (> with ``strict``; None too with ``optional``)."""
    return _field(default, Rule("number", minimum, strict, optional=optional))


def positive(default: Optional[float], optional: bool = False) -> Any:
    """:return: a field holding a finite number > 0 (None too with ``optional``)."""
    return number(default, 0.0, strict=True, optional=optional)


def choice(default: Any, choices: Tuple[Any, ...]) -> Any:
    """:return: a field holding one of ``choices``."""
    return _field(default, Rule("choice", choices=tuple(choices)))


def flag(default: bool) -> Any:
    """:return: a field holding a bool."""
    return _field(default, Rule("flag"))


def check_fields(config: Any, owner: str, error: Type[Exception]) -> None:
    """Apply every field's rule.

    :param config: a dataclass instance.
    :param owner: how the message names the config ("BeTop planner").
    :param error: the exception class raised.
    :raises error: ``<owner> '<field>' must be ..., got <value>`` for the first field that breaks its rule.
    """
    for f in dataclasses.fields(config):
        rule = f.metadata.get(RULE_KEY)
        if rule is None:
            continue
        value = getattr(config, f.name)
        problem = rule.problem(value)
        if problem is not None:
            raise error(f"{owner} '{f.name}' {problem}, got {value!r}")


class CheckedConfig:
    """Mixin of frozen config dataclasses whose fields carry rules (:func:`integer`, :func:`choice` ...).

    Subclasses set ``config_owner`` (named in the message) and ``config_error`` (raised).
    """

    config_owner: ClassVar[str] = "config"
    config_error: ClassVar[Type[Exception]] = ValueError

    def __post_init__(self) -> None:
        check_fields(self, self.config_owner, self.config_error)
