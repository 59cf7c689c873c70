"""Dataclasses from config overrides: the one check that a config names only real fields and that
every value has its field's declared type.

Values arrive from Hydra overrides and YAML (typed scalars; a string wherever the user typed
something YAML does not read as a number or a bool, e.g. ``num_threads=abc``) and from stored
configs. :func:`coerce_value` turns each into its field's declared type without loss, or refuses it
with one line that starts with the key (``planner.params.num_threads: expected an integer, got
'abc'``), instead of letting ``int('abc')`` or a string read as true fail later without a key:

- ``int``: integers, integral floats (``40.0``) and integer strings (``"40"``); never a bool;
- ``float``: real numbers and numeric strings (``"1e-3"``, ``"inf"``: range checks are the
  dataclass's own); never a bool;
- ``bool``: real bools and the words true / false / yes / no (any case); never a number, since
  ``1`` or ``"0"`` for a switch is more likely a slip than a choice;
- ``str``: strings only;
- ``Optional[X]``: None, the words null / none (when X is not ``str``), or an X;
- ``Literal[...]``: one of its values; ``Tuple[X, ...]`` / ``List[X]``: a sequence of X;
- a nested dataclass: an instance, or a mapping of its fields (coerced in turn, keys ``a.b.c``).

Other annotations are not judged here.
"""

from __future__ import annotations

import dataclasses
import functools
import numbers
import re
import typing
from typing import Any, Dict, Mapping, Sequence, cast

import numpy as np

TRUE_WORDS = ("true", "yes")
FALSE_WORDS = ("false", "no")
NONE_WORDS = ("null", "none")
_INTEGER_TEXT = re.compile(r"[+-]?\d+")


class WiringError(ValueError):
    """A config names a model / loss / spec field that does not exist."""


class FieldTypeError(WiringError):
    """A config value does not have its field's declared type; the message starts with the key.

    :param key: the config key, e.g. ``planner.params.num_threads``.
    :param problem: what is wrong, e.g. ``expected an integer, got 'abc'``.
    """

    def __init__(self, key: str, problem: str) -> None:
        super().__init__(f"{key}: {problem}")
        self.key = key
        self.problem = problem


def describe(annotation: Any) -> str:
    """:param annotation: a field's declared type. :return: what a value of it is, for messages."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is typing.Union:
        names = [describe(a) for a in args if a is not type(None)]
        return " or ".join(names) + (" or null" if type(None) in args else "")
    if origin is typing.Literal:
        return f"one of {list(args)}"
    if origin in (tuple, list):
        return "a list"
    if dataclasses.is_dataclass(annotation):
        return f"a mapping of {cast(type, annotation).__name__} fields"  # cast: an annotation is a class, not an instance
    return {int: "an integer", float: "a number", bool: "true or false (or yes / no)", str: "a string"}.get(
        annotation, getattr(annotation, "__name__", str(annotation))
    )


def _refuse(key: str, annotation: Any, value: Any) -> FieldTypeError:
    return FieldTypeError(key, f"expected {describe(annotation)}, got {value!r}")


def _to_int(value: Any, key: str) -> int:
    if isinstance(value, (bool, np.bool_)):
        raise _refuse(key, int, value)
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real) and np.isfinite(float(value)) and float(value).is_integer():
        return int(value)  # type: ignore[call-overload]  # typeshed's int() refuses numbers.Real (typed __trunc__ -> Integral)
    if isinstance(value, str) and _INTEGER_TEXT.fullmatch(value.strip()):
        return int(value.strip())
    raise _refuse(key, int, value)


def _to_float(value: Any, key: str) -> float:
    if isinstance(value, (bool, np.bool_)):
        raise _refuse(key, float, value)
    if isinstance(value, numbers.Real):
        return float(value)
    if isinstance(value, str):
        try:
            return float(value.strip())
        except ValueError:
            pass
    raise _refuse(key, float, value)


def _to_bool(value: Any, key: str) -> bool:
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, str) and value.strip().lower() in TRUE_WORDS + FALSE_WORDS:
        return value.strip().lower() in TRUE_WORDS
    raise _refuse(key, bool, value)


def _to_str(value: Any, key: str) -> str:
    if isinstance(value, str):
        return value
    raise _refuse(key, str, value)


_SCALARS = {int: _to_int, float: _to_float, bool: _to_bool, str: _to_str}


def _to_union(value: Any, annotation: Any, key: str) -> Any:
    args = typing.get_args(annotation)
    options = [a for a in args if a is not type(None)]
    if type(None) in args:
        if value is None:
            return None
        if str not in options and isinstance(value, str) and value.strip().lower() in NONE_WORDS:
            return None
    for option in options:  # the first type that takes the value without loss
        try:
            return coerce_value(value, option, key)
        except FieldTypeError:
            continue
    raise _refuse(key, annotation, value)


def _to_literal(value: Any, annotation: Any, key: str) -> Any:
    for choice in typing.get_args(annotation):
        # the type too: True == 1, and a choice of 1 must not accept a switch
        if type(value) is type(choice) and value == choice:
            return choice
    raise _refuse(key, annotation, value)


def _to_sequence(value: Any, annotation: Any, key: str) -> Any:
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, (Sequence, np.ndarray)):
        raise _refuse(key, annotation, value)
    if origin is tuple and args and args[-1] is not Ellipsis:  # a fixed-length tuple
        if len(value) != len(args):
            raise FieldTypeError(key, f"expected a list of {len(args)} values, got {value!r}")
        return tuple(coerce_value(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    item = args[0] if args else Any
    items = [coerce_value(v, item, f"{key}[{i}]") for i, v in enumerate(value)]
    return tuple(items) if origin is tuple else items


def coerce_value(value: Any, annotation: Any, key: str) -> Any:
    """A config value as its field's declared type (see the module docstring for what each accepts).

    :param value: the value as configured.
    :param annotation: the field's type (resolved, not a string).
    :param key: the config key, for the message.
    :return: the value, converted.
    :raises FieldTypeError: naming the key, when the value is not of that type.
    """
    origin = typing.get_origin(annotation)
    if origin is typing.Union:
        return _to_union(value, annotation, key)
    if origin is typing.Literal:
        return _to_literal(value, annotation, key)
    if origin in (tuple, list):
        return _to_sequence(value, annotation, key)
    if annotation in _SCALARS:
        return _SCALARS[annotation](value, key)
    if dataclasses.is_dataclass(annotation) and isinstance(annotation, type):
        if isinstance(value, annotation):
            return value
        if isinstance(value, Mapping):
            return dataclass_from(annotation, value, key)
        raise _refuse(key, annotation, value)
    return value  # Any, callables, arrays: not a config scalar, not judged here


@functools.lru_cache(maxsize=None)
def field_types(cls: type) -> Dict[str, Any]:
    """:param cls: a dataclass. :return: its fields' resolved types (modules use postponed annotations)."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints.get(f.name, Any) for f in dataclasses.fields(cls)}


def coerce_fields(classes: Sequence[type], values: Mapping[str, Any], what: str = "") -> Dict[str, Any]:
    """Coerce every value whose name is a field of one of ``classes`` by that field's type.

    Names that are no field are passed through unchanged: the caller names them (with the known
    fields), and a planner factory may take options of several config classes.

    :param classes: the dataclasses whose fields the values may set (the first that declares a name wins).
    :param values: field name -> value.
    :param what: the config node, prefixed to each key (``planner.params``); "" for bare field names.
    :return: the coerced values.
    :raises FieldTypeError: naming the first value that does not fit.
    """
    types: Dict[str, Any] = {}
    for cls in reversed(tuple(classes)):
        types.update(field_types(cls))
    out: Dict[str, Any] = {}
    for name, value in values.items():
        key = f"{what}.{name}" if what else str(name)
        out[name] = coerce_value(value, types[name], key) if name in types else value
    return out


def dataclass_from(cls: type, overrides: Mapping[str, Any], what: str) -> Any:
    """Build a dataclass from config overrides, naming unknown fields and values of the wrong type
    instead of a TypeError.

    :param cls: the dataclass.
    :param overrides: field values.
    :param what: the config node, for the message.
    :return: the instance.
    """
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise WiringError(f"{what}: unknown field(s) {unknown}; valid fields: {sorted(names)}")
    return cls(**coerce_fields((cls,), overrides, what))
