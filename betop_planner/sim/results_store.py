"""Per-scenario result rows on disk: one small JSON file each, written atomically, keyed by a config hash.

A row file is written to a temporary name in the same folder and moved into place with
``os.replace``, so a killed run leaves either the complete old row, the complete new row, or no
row, never half a file. A row is reused on a rerun only when its ``config_hash`` matches and it is
intact: each row carries ``row_sha256``, a digest of the rest of its content, and its schema is
checked on load (:func:`row_problem`). A row file that exists but fails either check (edited by
hand, truncated, written by an older version without a digest) is not trusted: it is recomputed
and a :class:`ResultsStoreWarning` names the file and the reason.
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
import re
import warnings
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Union

from betop_planner.common.io import atomic_write_text

ROW_SUFFIX = ".json"
#: the row field holding the digest of every other field
ROW_DIGEST_KEY = "row_sha256"
#: what a row's ``status`` may be (see :mod:`betop_planner.sim.runner`)
ROW_STATUSES = ("ok", "planner_failure", "error")
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


class ResultsStoreError(ValueError):
    """A results folder or row is malformed."""


class ResultsStoreWarning(UserWarning):
    """A stored row was not trusted (the message names the file and why); it will be recomputed."""


def row_digest(row: Mapping[str, object]) -> str:
    """Digest of a row's content, its own digest field left out.

    :param row: a JSON-safe row (as written or as read back).
    :return: hex sha256 of its canonical JSON.
    """
    body = {k: v for k, v in row.items() if k != ROW_DIGEST_KEY}
    text = json.dumps(json_safe(body), sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def row_problem(row: object, scenario_id: Optional[str] = None) -> Optional[str]:
    """What is wrong with a stored row, or None when it is intact.

    A row is intact when its digest matches its content and it has the runner's schema: a
    scenario id, a known ``status``, ``metrics`` mapping names to numbers or null, and at least one
    metric unless the status is ``error`` (a scored row without scores would poison every summary).

    :param row: the decoded JSON.
    :param scenario_id: the id the row must carry (None: any).
    :return: a one-line reason, or None.
    """
    if not isinstance(row, dict):
        return f"not a JSON object but {type(row).__name__}"
    if scenario_id is not None and row.get("scenario_id") != scenario_id:
        return f"scenario_id {row.get('scenario_id')!r} is not {scenario_id!r}"
    if ROW_DIGEST_KEY not in row:
        return f"no '{ROW_DIGEST_KEY}' (written by an older version, or edited)"
    if row[ROW_DIGEST_KEY] != row_digest(row):
        return f"'{ROW_DIGEST_KEY}' does not match the content (edited or damaged)"
    status = row.get("status")
    if status not in ROW_STATUSES:
        return f"status {status!r} is not one of {list(ROW_STATUSES)}"
    metrics = row.get("metrics")
    if not isinstance(metrics, dict):
        return f"metrics is {type(metrics).__name__}, not a mapping"
    bad = [k for k, v in metrics.items() if v is not None and (isinstance(v, bool) or not isinstance(v, numbers.Real))]
    if bad:
        return f"metrics {bad[:5]} are not numbers"
    if status != "error" and not metrics:
        return f"status '{status}' with no metrics"
    if not isinstance(row.get("config_hash"), str):
        return "no config_hash"
    return None


def run_config_hash(config: Mapping[str, object]) -> str:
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
        body = json_safe({k: v for k, v in row.items() if k != ROW_DIGEST_KEY})
        body[ROW_DIGEST_KEY] = row_digest(body)
        atomic_write_text(target, json.dumps(body, sort_keys=True, indent=1, allow_nan=False))
        return target

    def read(self, scenario_id: str, expected_hash: Optional[str] = None) -> Optional[Dict[str, object]]:
        """Read a row, or None when absent, made with another configuration, or not intact.

        A file that exists but is not an intact row (:func:`row_problem`) gives a
        :class:`ResultsStoreWarning` naming it: it is recomputed, not trusted.

        :param scenario_id: scenario id.
        :param expected_hash: the ``config_hash`` the row must carry; None accepts any.
        :return: the row or None.
        """
        target = self.path(scenario_id)
        if not target.is_file():
            return None
        row = self._load(target, scenario_id)
        if row is None or (expected_hash is not None and row.get("config_hash") != expected_hash):
            return None  # another configuration's row is expected, not suspicious: no warning
        return row

    def _load(self, path: Path, scenario_id: Optional[str]) -> Optional[Dict[str, object]]:
        """:return: the intact row in ``path``, or None after warning why it is not trusted."""
        try:
            with open(path, "r", encoding="utf-8") as f:
                row = json.load(f)
        except (OSError, ValueError) as error:
            problem: Optional[str] = f"cannot be read as JSON ({type(error).__name__})"
        else:
            problem = row_problem(row, scenario_id)
        if problem is not None:
            warnings.warn(f"result row {path} is not trusted and will be recomputed: {problem}", ResultsStoreWarning, stacklevel=3)
            return None
        return row

    def load_all(self) -> List[Dict[str, object]]:
        """:return: every intact row in the folder, sorted by scenario id (others warned about and skipped)."""
        rows = [self._load(path, None) for path in sorted(self.out_dir.glob("*" + ROW_SUFFIX))]
        return sorted((r for r in rows if r is not None), key=lambda r: str(r["scenario_id"]))
