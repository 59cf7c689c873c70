"""Every config value is coerced by its field's declared type, and every type error names its key.

``betop simulate planner.params.num_threads=abc`` used to fail inside torch with ``invalid literal
for int()`` and no key; a switch given as ``"no"`` read as true. Now the registry coerces each
planner option by its config field's type before a planner sees it
(``betop_planner/common/overrides.py``), and refuses what does not fit with one line starting with
the key.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import typing
from typing import Any, List, Literal, Optional, Tuple

import pytest

from betop_planner.app.cli import main
from betop_planner.common.overrides import FieldTypeError, coerce_fields, coerce_value, dataclass_from, field_types
from betop_planner.model.config import ModelConfig
from betop_planner.planners import registry
from betop_planner.planners.baselines import PlannerConfigError
from betop_planner.planners.pdm.pdm_closed import PDMClosedConfig
from betop_planner.planners.pdm.proposals import ProposalConfig
from betop_planner.planners.registry import PLANNER_PARAMS_KEY, build_planner

needs_torch = pytest.mark.skipif(importlib.util.find_spec("torch") is None, reason="needs torch")
TORCH_PLANNERS = ("betop", "betop_network", "betop_pdm")


# ------------------------------------------------------------------ one value at a time
@pytest.mark.parametrize(
    "annotation, value, expected",
    [
        (int, 4, 4),
        (int, "40", 40),
        (int, " -3 ", -3),
        (int, 40.0, 40),
        (float, 2, 2.0),
        (float, "1e-3", 1e-3),
        (float, 0.5, 0.5),
        (bool, True, True),
        (bool, "no", False),
        (bool, "YES", True),
        (bool, "False", False),
        (str, "cpu", "cpu"),
        (Optional[int], None, None),
        (Optional[int], "null", None),
        (Optional[int], "8", 8),
        (Optional[str], "none", "none"),  # a string field keeps the word: it may be a name
        (Literal["a", "b"], "b", "b"),
        (Tuple[float, ...], [1, "2.5"], (1.0, 2.5)),
        (Tuple[int, str], (1, "x"), (1, "x")),
        (List[int], (1, 2), [1, 2]),
        (Any, object, object),
    ],
)
def test_a_value_of_the_declared_type_is_taken_without_loss(annotation, value, expected):
    out = coerce_value(value, annotation, "k")
    assert out == expected and type(out) is type(expected)


@pytest.mark.parametrize(
    "annotation, value, problem",
    [
        (int, "abc", "expected an integer, got 'abc'"),
        (int, 4.5, "expected an integer, got 4.5"),
        (int, "4.0", "expected an integer, got '4.0'"),
        (int, True, "expected an integer, got True"),
        (float, "fast", "expected a number, got 'fast'"),
        (float, False, "expected a number, got False"),
        (bool, 1, "expected true or false (or yes / no), got 1"),
        (bool, 0, "expected true or false (or yes / no), got 0"),
        (bool, "1", "expected true or false (or yes / no), got '1'"),
        (bool, "maybe", "expected true or false (or yes / no), got 'maybe'"),
        (bool, None, "expected true or false (or yes / no), got None"),
        (str, 3, "expected a string, got 3"),
        (Optional[int], "abc", "expected an integer or null, got 'abc'"),
        (Literal["a", "b"], "c", "expected one of ['a', 'b'], got 'c'"),
        (Literal[1, 2], True, "expected one of [1, 2], got True"),
        (Tuple[float, ...], "1,2", "expected a list, got '1,2'"),
        (Tuple[int, str], [1], "expected a list of 2 values, got [1]"),
        (ProposalConfig, 3, "expected a mapping of ProposalConfig fields, got 3"),
    ],
)
def test_a_value_of_another_type_is_refused_in_one_line_naming_its_key(annotation, value, problem):
    with pytest.raises(FieldTypeError) as caught:
        coerce_value(value, annotation, "planner.params.x")
    assert str(caught.value) == f"planner.params.x: {problem}"
    assert "\n" not in str(caught.value) and caught.value.key == "planner.params.x"


def test_sequence_items_and_nested_fields_are_named_by_their_path():
    with pytest.raises(FieldTypeError, match=r"^k\[1\]: expected a number, got 'x'$"):
        coerce_value([1.0, "x"], Tuple[float, ...], "k")
    with pytest.raises(FieldTypeError, match=r"^planner\.params\.proposal\.headway_time: expected a number, got 'x'$"):
        coerce_fields((PDMClosedConfig,), {"proposal": {"headway_time": "x"}}, PLANNER_PARAMS_KEY)
    nested = coerce_fields((PDMClosedConfig,), {"proposal": {"headway_time": "2"}}, PLANNER_PARAMS_KEY)["proposal"]
    assert isinstance(nested, ProposalConfig) and nested.headway_time == 2.0


def test_dataclass_from_coerces_and_names_the_node():
    assert dataclass_from(ModelConfig, {"d_model": "64"}, "model").d_model == 64
    with pytest.raises(FieldTypeError, match=r"^model\.d_model: expected an integer, got 'wide'$"):
        dataclass_from(ModelConfig, {"d_model": "wide"}, "model")


# ------------------------------------------------------------------ every field of every planner
def _option_classes(name: str) -> Tuple[type, ...]:
    return tuple(registry._OPTION_TYPES[name]())


def _planner_names() -> List[Any]:
    return [pytest.param(n, marks=needs_torch) if n in TORCH_PLANNERS else n for n in registry.available_planners()]


def _wrong_value(annotation: Any) -> Any:
    """A value no field of this type takes: a number where strings are taken, a word elsewhere."""
    accepted = typing.get_args(annotation) if typing.get_origin(annotation) is typing.Union else (annotation,)
    return 12345 if str in accepted or typing.get_origin(annotation) is Literal else "not-a-value"


@pytest.mark.parametrize("name", _planner_names())
def test_every_option_of_every_registered_planner_is_typed_and_named(name):
    classes = _option_classes(name)  # every registered planner declares its option types
    fields = {k: v for cls in classes for k, v in field_types(cls).items()}
    assert fields
    for field, annotation in fields.items():
        with pytest.raises(PlannerConfigError) as caught:
            build_planner(name, **{field: _wrong_value(annotation)})
        assert str(caught.value).startswith(f"planner.params.{field}: expected "), str(caught.value)


@pytest.mark.parametrize("name", _planner_names())
def test_the_defaults_of_every_planner_pass_the_coercion_unchanged(name):
    for cls in _option_classes(name):
        default = cls()
        values = {f.name: getattr(default, f.name) for f in dataclasses.fields(cls)}
        assert coerce_fields((cls,), values, PLANNER_PARAMS_KEY) == values


def test_switches_and_numbers_from_the_command_line_reach_the_config_typed():
    planner = build_planner("idm", use_speed_limit="no", planned_trajectory_samples="16", target_velocity="12")
    assert planner.config.use_speed_limit is False
    assert planner.config.planned_trajectory_samples == 16 and planner.config.target_velocity == 12.0
    with pytest.raises(PlannerConfigError, match=r"^planner\.params\.use_speed_limit: expected true or false"):
        build_planner("idm", use_speed_limit=1)  # never a number for a switch
    with pytest.raises(ValueError, match=r"no option\(s\) \['nosuch'\]"):
        build_planner("idm", nosuch="1")  # unknown names are still named by the factory
    with pytest.raises(PlannerConfigError, match=r"^planner\.params\.proposal: unknown field\(s\) \['headway'\]"):
        build_planner("pdm_closed", proposal={"headway": 1.0})  # and so are a nested config's


def test_a_planner_registered_with_option_types_is_coerced_and_without_them_is_not():
    seen = {}

    def factory(**options):
        seen.update(options)
        return build_planner("constant_velocity")

    try:
        registry.register_planner("typed_test", factory, option_types=lambda: (PDMClosedConfig,))
        build_planner("typed_test", strict="yes")
        assert seen == {"strict": True}
        registry.register_planner("typed_test", factory, overwrite=True)
        build_planner("typed_test", strict="yes")
        assert seen == {"strict": "yes"}
    finally:
        registry._REGISTRY.pop("typed_test", None)
        registry._OPTION_TYPES.pop("typed_test", None)


@needs_torch
def test_simulate_with_a_mistyped_option_stops_with_one_line_naming_the_key(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["simulate", "scenarios=cut_in:10000", "workers=1", f"output_dir={out}", "planner.params.num_threads=abc"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "planner.params.num_threads: expected an integer or null, got 'abc'" in err[0], err[0]
    assert "invalid literal" not in err[0]
