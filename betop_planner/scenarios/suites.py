"""Named sets of synthetic scenarios, as (scenario_type, seed) pairs, and a parser for explicit lists.

Seed ranges are fixed per suite so that the test suite never overlaps what a model was trained
or validated on: train uses seeds [0, 200), val [200, 220), test [10000, 10020); ``train_large``
adds seeds [1000, 2000) (5x train's scenarios, for long runs: ``"scenarios='train,train_large'"`` quoted for Hydra,
also disjoint from val, test and the Inter pool); mini is the
first two test seeds of every type (a quick held-out check for CI). ``inter_pool`` (seeds
[10000, 10080), held out like test) is what ``betop mine`` searches, and ``inter`` is the list it
mined with the paper's Test14-Inter criterion, shipped in ``scenarios/data/synthetic_inter.yaml``.
``val_inter_pool`` (seeds [20000, 20240), disjoint from every other suite) and ``val_inter`` (its
mined list, ``scenarios/data/synthetic_val_inter.yaml``) are the same criterion on seeds that may
be tuned on: Synthetic-Inter's validation counterpart.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

from betop_planner.scenarios.catalog import SCENARIO_TYPES

ScenarioRef = Tuple[str, int]


class SuiteError(ValueError):
    """Unknown suite, unknown scenario type or a malformed scenario list."""


@dataclass(frozen=True)
class SuiteSpec:
    """Seeds ``first_seed .. first_seed + seeds_per_type - 1`` of every scenario type.

    :param first_seed: first seed.
    :param seeds_per_type: seeds per type.
    """

    first_seed: int
    seeds_per_type: int

    def seeds(self) -> range:
        """:return: the seeds of the suite."""
        return range(self.first_seed, self.first_seed + self.seeds_per_type)


SUITES: Dict[str, SuiteSpec] = {
    "train": SuiteSpec(0, 200),
    "train_large": SuiteSpec(1000, 1000),
    "val": SuiteSpec(200, 20),
    "test": SuiteSpec(10000, 20),
    "mini": SuiteSpec(10000, 2),
    "inter_pool": SuiteSpec(10000, 80),
    "val_inter_pool": SuiteSpec(20000, 240),
}
#: suites that are mined lists shipped with the package: name -> file
MINED_SUITES: Dict[str, Path] = {
    "inter": Path(__file__).with_name("data") / "synthetic_inter.yaml",
    "val_inter": Path(__file__).with_name("data") / "synthetic_val_inter.yaml",
}


def mined_suite(name: str) -> List[ScenarioRef]:
    """:param name: a key of :data:`MINED_SUITES`. :return: its (type, seed) pairs in file order."""
    import yaml  # PyYAML ships with hydra-core

    path = MINED_SUITES[name]
    if not path.exists():
        raise SuiteError(f"suite '{name}': its list {path} is missing; write it with `betop mine out={path}`")
    doc = yaml.safe_load(path.read_text())
    try:
        return [(str(e["scenario_type"]), int(e["seed"])) for e in doc["scenarios"]]
    except (KeyError, TypeError) as error:
        raise SuiteError(f"suite '{name}': {path} is not a mined list ({error})") from None


def _check_types(types: Sequence[str]) -> None:
    bad = [t for t in types if t not in SCENARIO_TYPES]
    if bad:
        raise SuiteError(f"unknown scenario types {bad}; valid choices: {list(SCENARIO_TYPES)}")


def suite(name: str, types: Optional[Sequence[str]] = None) -> List[ScenarioRef]:
    """Scenarios of a named suite, type-major and in seed order.

    :param name: one of :data:`SUITES` ('train', 'train_large', 'val', 'test', 'mini', 'inter_pool',
        'val_inter_pool') or of :data:`MINED_SUITES` ('inter', 'val_inter').
    :param types: restrict to these scenario types (default: all).
    :return: (scenario_type, seed) pairs.
    """
    if name not in SUITES and name not in MINED_SUITES:
        raise SuiteError(f"unknown suite '{name}'; valid choices: {sorted(SUITES) + sorted(MINED_SUITES)}")
    types = list(SCENARIO_TYPES if types is None else types)
    _check_types(types)
    if name in MINED_SUITES:
        return [ref for ref in mined_suite(name) if ref[0] in types]
    return [(t, s) for t in types for s in SUITES[name].seeds()]


#: most scenarios one list may name: a typo such as ``0-99999999999`` is refused before a list of
#: that size is allocated (the largest shipped suite is a few thousand scenarios)
MAX_LISTED_SCENARIOS = 100_000


def _parse_seeds(text: str, item: str) -> List[int]:
    seeds: List[int] = []
    for part in text.split("+"):
        part = part.strip()
        try:
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                if hi < lo:
                    raise ValueError
                if hi - lo + 1 + len(seeds) > MAX_LISTED_SCENARIOS:
                    raise SuiteError(f"seeds '{part}' in '{item}' name {hi - lo + 1:,} scenarios; at most {MAX_LISTED_SCENARIOS:,} per list")
                seeds.extend(range(lo, hi + 1))
            else:
                seeds.append(int(part))
        except SuiteError:
            raise
        except ValueError:
            raise SuiteError(f"bad seeds '{part}' in '{item}': use N, N-M (inclusive) or N+M") from None
    if any(s < 0 for s in seeds):
        raise SuiteError(f"seeds must be non-negative in '{item}'")
    return seeds


def parse_scenarios(spec: str) -> List[ScenarioRef]:
    """Parse an explicit scenario list.

    Items are comma separated: ``type:seeds`` where seeds is ``N``, ``N-M`` (inclusive) or
    several joined by ``+``; ``all:seeds`` expands to every type; a bare suite name expands to
    that suite. Duplicates are dropped, first occurrence kept (:func:`parse_scenario_list` also
    names them). A list that names no scenario (``",,,"``) is an error.
    Example: ``"cut_in:0-9,stop_and_go:3,all:7+9,mini"``.

    :param spec: the list.
    :return: (scenario_type, seed) pairs.
    """
    return parse_scenario_list(spec)[0]


def parse_scenario_list(spec: str) -> Tuple[List[ScenarioRef], List[ScenarioRef]]:
    """Parse an explicit scenario list (see :func:`parse_scenarios`) and say which scenarios it repeats.

    :param spec: the list.
    :return: (the scenarios, first occurrence kept; those named more than once, in first-seen order).
    """
    if not spec or not spec.strip():
        raise SuiteError("empty scenario list")
    out: List[ScenarioRef] = []
    for item in spec.split(","):
        item = item.strip()
        if not item:
            continue
        if ":" not in item:
            out.extend(suite(item))
            continue
        name, seeds_text = item.split(":", 1)
        name = name.strip()
        types = list(SCENARIO_TYPES) if name == "all" else [name]
        _check_types(types)
        seeds = _parse_seeds(seeds_text, item)
        if len(out) + len(types) * len(seeds) > MAX_LISTED_SCENARIOS:
            raise SuiteError(f"'{spec[:80]}' names more than {MAX_LISTED_SCENARIOS:,} scenarios")
        out.extend((t, s) for t in types for s in seeds)
    if not out:  # only separators, e.g. ",,,": refused before a run makes a folder for nothing
        raise SuiteError(f"scenario list '{spec[:80]}' names no scenarios; use e.g. 'cut_in:0-9,stop_and_go:3'")
    counts: Dict[ScenarioRef, int] = {}
    for ref in out:
        counts[ref] = counts.get(ref, 0) + 1  # dicts keep first-seen order
    return list(counts), [ref for ref, n in counts.items() if n > 1]
