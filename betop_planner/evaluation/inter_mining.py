"""Test14-Inter mining: scenarios the expert solves but a constant-acceleration vehicle does not.

The BeTop paper's criterion (appendix "Test14-Inter"):
``PDMScore(CAV) < gamma  and  PDMScore(expert) >= 1 - gamma`` with ``gamma = 0.1``, where CAV is
the constant-acceleration planner
(:class:`~betop_planner.planners.constant_acceleration.ConstantAccelerationPlanner`) and the expert
is log replay; both PDMScores are computed at the scenario's start
(:func:`~betop_planner.evaluation.pdm_score.pdm_score_scenarios`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable, Dict, List, Mapping, Optional, Sequence, SupportsFloat, Tuple, Union, cast

from betop_planner.common.io import atomic_write_text
from betop_planner.evaluation.pdm_score import PDMScoreVersion, pdm_score_scenarios
from betop_planner.planners.baselines import LogReplayPlanner
from betop_planner.planners.constant_acceleration import ConstantAccelerationPlanner
from betop_planner.scene import ScenarioLog

GAMMA = 0.1  # the paper's threshold
ScenarioKey = Tuple[str, int]


class MiningError(ValueError):
    """Inconsistent score tables or a bad threshold."""


def is_inter(cav_score: float, expert_score: float, gamma: float = GAMMA) -> bool:
    """:param cav_score: PDMScore of the constant-acceleration planner. :param expert_score: of the expert.
    :param gamma: threshold in (0, 0.5). :return: the paper's criterion."""
    if not 0.0 < gamma < 0.5:
        raise MiningError(f"gamma must lie in (0, 0.5), got {gamma}")
    return bool(cav_score < gamma and expert_score >= 1.0 - gamma)


def select_inter(cav_scores: Mapping[ScenarioKey, float], expert_scores: Mapping[ScenarioKey, float], gamma: float = GAMMA) -> List[ScenarioKey]:
    """Apply the criterion to score tables.

    :param cav_scores: (type, seed) -> PDMScore of the constant-acceleration planner.
    :param expert_scores: (type, seed) -> PDMScore of the expert; must hold the same keys.
    :param gamma: threshold.
    :return: the mined (type, seed) pairs, in ``cav_scores`` order.
    """
    missing = sorted(set(cav_scores) ^ set(expert_scores))
    if missing:
        raise MiningError(f"score tables disagree on scenarios {missing[:5]}")
    return [key for key, cav in cav_scores.items() if is_inter(cav, expert_scores[key], gamma)]


def mine_inter(
    specs: Sequence[ScenarioKey],
    version: Union[PDMScoreVersion, str] = PDMScoreVersion.V1_0,
    gamma: float = GAMMA,
    log_factory: Optional[Callable[[object], ScenarioLog]] = None,
    out_path: Optional[Union[str, Path]] = None,
) -> List[ScenarioKey]:
    """Score CAV and the expert on every scenario and keep those that meet the criterion.

    :param specs: candidate (type, seed) pairs.
    :param version: PDMScore version.
    :param gamma: threshold.
    :param log_factory: spec -> log; default the package's generator.
    :param out_path: write the mined list (JSON, or YAML for a .yaml / .yml name) with the criterion.
    :return: mined (type, seed) pairs.
    """
    version = PDMScoreVersion.parse(version)
    keys = [(str(t), int(s)) for t, s in specs]
    cav = pdm_score_scenarios(keys, ConstantAccelerationPlanner, version, log_factory=log_factory)
    expert = pdm_score_scenarios(keys, LogReplayPlanner, version, log_factory=log_factory)
    # cast: a row's score is a float (pdm_score_scenarios)
    cav_scores = {k: float(cast(SupportsFloat, r["score"])) for k, r in zip(keys, cav)}
    expert_scores = {k: float(cast(SupportsFloat, r["score"])) for k, r in zip(keys, expert)}
    mined = select_inter(cav_scores, expert_scores, gamma)
    if out_path is not None:
        write_mined(out_path, mined, version, gamma, cav_scores, expert_scores)
    return mined


def write_mined(
    path: Union[str, Path],
    mined: Sequence[ScenarioKey],
    version: Union[PDMScoreVersion, str],
    gamma: float,
    cav_scores: Optional[Mapping[ScenarioKey, float]] = None,
    expert_scores: Optional[Mapping[ScenarioKey, float]] = None,
    num_candidates: Optional[int] = None,
) -> Path:
    """Write the mined list with its criterion, atomically.

    :param path: .json, .yaml or .yml file.
    :param mined: mined (type, seed) pairs.
    :param version: PDMScore version used.
    :param gamma: threshold used.
    :param cav_scores: optional scores, recorded per mined scenario.
    :param expert_scores: optional scores, recorded per mined scenario.
    :param num_candidates: scenarios searched (default: the number of CAV scores).
    :return: the path.
    """
    path = Path(path)
    doc: Dict[str, object] = {
        "criterion": f"PDMScore(constant_acceleration) < {gamma} and PDMScore(log_replay) >= {1.0 - gamma}",
        "gamma": gamma,
        "pdm_score_version": PDMScoreVersion.parse(version).value,
        "num_candidates": num_candidates if num_candidates is not None else (len(cav_scores) if cav_scores is not None else None),
        "scenarios": [
            {
                "scenario_type": t,
                "seed": s,
                **({"cav_score": cav_scores[(t, s)]} if cav_scores else {}),
                **({"expert_score": expert_scores[(t, s)]} if expert_scores else {}),
            }
            for t, s in mined
        ],
    }
    if path.suffix in (".yaml", ".yml"):
        import yaml  # PyYAML ships with hydra-core

        text = yaml.safe_dump(doc, sort_keys=False)
    else:
        text = json.dumps(doc, indent=2)
    return atomic_write_text(path, text)


def read_mined(path: Union[str, Path]) -> List[ScenarioKey]:
    """:param path: a file written by :func:`write_mined`. :return: its (type, seed) pairs."""
    path = Path(path)
    text = path.read_text()
    if path.suffix in (".yaml", ".yml"):
        import yaml

        doc = yaml.safe_load(text)
    else:
        doc = json.loads(text)
    return [(str(e["scenario_type"]), int(e["seed"])) for e in doc["scenarios"]]
