"""Per-scenario result rows on disk: one small JSON file each, written atomically, keyed by a config hash.

A row file is written to a temporary name in the same folder and moved into place with
``os.replace``, so a killed run leaves either the complete old row, the complete new row, or no
row, never half a file. A row is reused on a rerun only when its ``config_hash`` matches.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Union

from betop_planner.common.io import atomic_write_text

ROW_SUFFIX = ".json"
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


class ResultsStoreError(ValueError):
    """A results folder or row is malformed."""


def config_hash(config: Mapping[str, object]) -> str:
    """Stable hash of a configuration (JSON with sorted keys; non-JSON values by their ``str``).

    :param config: what determines a scenario's result (challenge, planner, spec, versions).
    :return: 16 hex digits.
    """
    text = json.dumps(config, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def row_filename(scenario_id: str) -> str:
    """:param scenario_id: e.g. ``"cut_in/0003"``. :return: a safe file name, e.g. ``"cut_in__0003.json"``."""
    if not scenario_id:
        raise ResultsStoreError("scenario_id must be a non-empty string")
    return _UNSAFE.sub("_", scenario_id.replace("/", "__")) + ROW_SUFFIX


def json_safe(value: object) -> object:
    """Make a value JSON-standard: non-finite floats become None, numpy scalars plain numbers.

    :param value: a row value (nested dicts / lists allowed).
    :return: the cleaned value.
    """
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        return json_safe(value.tolist())  # numpy arrays and scalars
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


class ResultsStore:
    """A folder of row files.

    :param out_dir: the folder (created when missing).
    """

    def __init__(self, out_dir: Union[str, Path]) -> None:
        self.out_dir = Path(out_dir)
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise ResultsStoreError(f"results path '{self.out_dir}' exists and is not a folder")
        self.out_dir.mkdir(parents=True, exist_ok=True)

    def path(self, scenario_id: str) -> Path:
        """:param scenario_id: scenario id. :return: its row file."""
        return self.out_dir / row_filename(scenario_id)

    def write(self, row: Mapping[str, object]) -> Path:
        """Write a row atomically (temporary file + ``os.replace``).

        :param row: the row; must hold ``scenario_id``.
        :return: the row file.
        """
        if "scenario_id" not in row:
            raise ResultsStoreError("a result row needs a 'scenario_id'")
        target = self.path(str(row["scenario_id"]))
        atomic_write_text(target, json.dumps(json_safe(row), sort_keys=True, indent=1, allow_nan=False))
        return target

    def read(self, scenario_id: str, expected_hash: Optional[str] = None) -> Optional[Dict[str, object]]:
        """Read a row, or None when absent, unreadable or made with another configuration.

        :param scenario_id: scenario id.
        :param expected_hash: the ``config_hash`` the row must carry; None accepts any.
        :return: the row or None.
        """
        target = self.path(scenario_id)
        if not target.is_file():
            return None
        try:
            with open(target, "r", encoding="utf-8") as f:
                row = json.load(f)
        except (OSError, json.JSONDecodeError):
            return None  # a foreign or damaged file is recomputed, not trusted
        if not isinstance(row, dict) or row.get("scenario_id") != scenario_id:
            return None
        if expected_hash is not None and row.get("config_hash") != expected_hash:
            return None
        return row

    def load_all(self) -> List[Dict[str, object]]:
        """:return: every readable row in the folder, sorted by scenario id."""
        rows = []
        for path in sorted(self.out_dir.glob("*" + ROW_SUFFIX)):
            try:
                with open(path, "r", encoding="utf-8") as f:
                    row = json.load(f)
            except (OSError, json.JSONDecodeError):
                continue
            if isinstance(row, dict) and "scenario_id" in row:
                rows.append(row)
        return sorted(rows, key=lambda r: str(r["scenario_id"]))
