"""Per-scenario result rows on disk: one small JSON file each, written atomically, keyed by a config hash.

A row file is written to a temporary name in the same folder and moved into place with
``os.replace``, so a killed run leaves either the complete old row, the complete new row, or no
row, never half a file. A row is reused on a rerun only when its ``config_hash`` matches and it is
intact: each row carries ``row_sha256``, a digest of the rest of its content, and its schema is
checked on load (:func:`row_problem`). A row file that exists but fails either check (edited by
hand, truncated, written by an older version without a digest) is not trusted: it is recomputed
and a :class:`ResultsStoreWarning` names the file and the reason.

One run owns a folder at a time (:meth:`ResultsStore.claim`): a live run holds an ``flock`` on
``.betop_run.lock`` (the file names its pid; the kernel drops the lock when that process dies, so a
lock left by a killed run is stale and simply taken), and ``.betop_run.owner`` names the
configuration whose rows the folder holds. A run of another configuration is refused (the message
names both and the keys they differ in) unless it asks to overwrite, which removes the old rows. A
folder of rows written before owner files existed is refused when one of its rows of this run's
scenarios carries another configuration hash.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import math
import numbers
import os
import re
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterator, List, Mapping, Optional, Tuple, Union, cast

from betop_planner.common.io import atomic_write_text

ROW_SUFFIX = ".json"
#: the row field holding the digest of every other field
ROW_DIGEST_KEY = "row_sha256"
#: what a row's ``status`` may be (see :mod:`betop_planner.sim.runner`)
ROW_STATUSES = ("ok", "planner_failure", "error")
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")
#: the configuration whose rows a folder holds (JSON; not ``*.json``, so globs for rows skip it)
OWNER_FILE = ".betop_run.owner"
#: held with ``flock`` by the live run writing the folder; holds that run's pid and description
LOCK_FILE = ".betop_run.lock"
#: at most this many differing keys are named in a refusal
_MAX_NAMED_KEYS = 4
_MAX_VALUE_CHARS = 40


class ResultsStoreError(ValueError):
    """A results folder or row is malformed."""


class FolderBusyError(ResultsStoreError):
    """Another live run is writing the folder."""


class FolderOwnedError(ResultsStoreError):
    """The folder holds rows of another configuration."""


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


@dataclass(frozen=True)
class RunOwner:
    """The configuration a run computes its rows with, as an owner file records it.

    :param label: a short description for messages, e.g. ``planner=idm challenge=closed_loop_nonreactive_agents``.
    :param config: what determines the rows (the rows' config hash is this plus the scenario id).
    """

    label: str
    config: Mapping[str, object]

    @property
    def config_hash(self) -> str:
        """:return: :func:`run_config_hash` of the configuration."""
        return run_config_hash(self.config)


# folders whose lock this process holds: resolved path -> [fd, depth]. Re-entrant because a command
# and the runner it calls both claim the folder, and two flocks of one process on two open files of
# the same lock file would refuse each other.
_HELD: Dict[str, List[int]] = {}


def _lock_holder(fd: int) -> str:
    """:param fd: the open lock file. :return: who holds it, as its content says (pid and run)."""
    try:
        info = json.loads(os.pread(fd, 4096, 0).decode("utf-8"))
        return f"pid {int(info['pid'])}: {info['run']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "pid unknown"


@contextmanager
def folder_lock(folder: Union[str, Path], label: str) -> Iterator[None]:
    """Hold the folder's lock file while a run writes it (re-entrant within this process).

    :param folder: the results folder (created when missing).
    :param label: this run, for the message another run gets.
    :raises FolderBusyError: another live process holds the lock.
    """
    folder = Path(folder)
    key = str(folder.resolve())
    if key in _HELD:
        _HELD[key][1] += 1
        try:
            yield
        finally:
            _HELD[key][1] -= 1
        return
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise FolderBusyError(
                f"output folder '{folder}' is being written by another run ({_lock_holder(fd)}); wait for it to finish, or choose another output_dir"
            ) from None
        except OSError as error:  # a file system without flock (some network mounts): run unlocked
            warnings.warn(f"cannot lock {folder / LOCK_FILE} ({error.strerror}); running without a lock", ResultsStoreWarning, stacklevel=3)
        # a lock file naming a dead pid is stale: the kernel dropped that process's lock, so it is simply taken
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps({"pid": os.getpid(), "run": label}).encode("utf-8"), 0)
        _HELD[key] = [fd, 1]
        try:
            yield
        finally:
            del _HELD[key]
    finally:
        # closing drops the lock; the file stays (unlinking it would let a run that opened it meanwhile
        # lock a file the next run never sees)
        os.close(fd)


_ABSENT = object()


def _flatten(value: object, prefix: str = "") -> Dict[str, object]:
    if isinstance(value, Mapping) and value:
        out: Dict[str, object] = {}
        for k, v in value.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: value}


def config_differences(here: Mapping[str, object], there: Mapping[str, object]) -> List[Tuple[str, object, object]]:
    """The keys two run configurations differ in.

    :param here: this run's configuration.
    :param there: the stored one.
    :return: (dotted key, value here, value there) sorted by key; a key one side lacks has a
        sentinel value there (shown as ``absent``). Keys of the run config (``run_config.*``, what
        a command was given) are named without that prefix, and alone when any of them differs:
        the derived fields (the planner factory's description) differ with them.
    """
    a, b = _flatten(json_safe(here)), _flatten(json_safe(there))
    keys = sorted(k for k in set(a) | set(b) if a.get(k, _ABSENT) != b.get(k, _ABSENT))
    given = [k for k in keys if k.startswith("run_config.")]
    return [(k.split(".", 1)[1] if given else k, a.get(k, _ABSENT), b.get(k, _ABSENT)) for k in (given or keys)]


def _shown(value: object) -> str:
    text = "absent" if value is _ABSENT else repr(value)
    return text if len(text) <= _MAX_VALUE_CHARS else text[: _MAX_VALUE_CHARS - 3] + "..."


def _describe_differences(here: Mapping[str, object], there: Mapping[str, object]) -> str:
    diffs = config_differences(here, there)
    if not diffs:
        return "their descriptions match but not their hashes (another version of the package)"
    named = ", ".join(f"{k} ({_shown(a)} here, {_shown(b)} there)" for k, a, b in diffs[:_MAX_NAMED_KEYS])
    more = f" and {len(diffs) - _MAX_NAMED_KEYS} more keys" if len(diffs) > _MAX_NAMED_KEYS else ""
    return f"they differ in {named}{more}"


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
        body = cast(Dict[str, object], json_safe({k: v for k, v in row.items() if k != ROW_DIGEST_KEY}))  # cast: a mapping comes back a dict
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

    def owner(self) -> Optional[Dict[str, object]]:
        """:return: the folder's owner record (``label``, ``config_hash``, ``config``), or None when it has none.

        An owner file that cannot be read gives a record with no hash, which matches no run."""
        path = self.out_dir / OWNER_FILE
        if not path.exists():
            return None
        try:
            record = json.loads(path.read_text(encoding="utf-8"))
            if isinstance(record, dict) and isinstance(record.get("config_hash"), str):
                return record
            problem = "not an owner record"
        except (OSError, ValueError) as error:
            problem = f"{type(error).__name__}"
        return {"label": f"unknown: {path} cannot be read ({problem})", "config_hash": None, "config": None}

    @contextmanager
    def claim(self, owner: RunOwner, row_hashes: Mapping[str, str], overwrite: bool = False) -> Iterator[None]:
        """Own the folder for a run: hold its lock, refuse (or with ``overwrite`` remove) another configuration's rows.

        :param owner: this run.
        :param row_hashes: scenario id -> the config hash this run gives its row (checks a folder of
            rows written before owner files existed).
        :param overwrite: remove the folder's rows (any configuration's) instead of refusing.
        :raises FolderBusyError: another live run writes the folder.
        :raises FolderOwnedError: the folder holds another configuration's rows.
        """
        with folder_lock(self.out_dir, owner.label):
            if overwrite:
                self.remove_rows()
            else:
                self._check_owner(owner, row_hashes)
            stored = self.owner()
            if stored is None or stored.get("config_hash") != owner.config_hash:
                record = {"label": owner.label, "config_hash": owner.config_hash, "config": json_safe(owner.config)}
                atomic_write_text(self.out_dir / OWNER_FILE, json.dumps(record, sort_keys=True, indent=1) + "\n")
            yield

    def _check_owner(self, owner: RunOwner, row_hashes: Mapping[str, str]) -> None:
        """:raises FolderOwnedError: when the owner file, or (without one) a row, names another configuration."""
        stored = self.owner()
        where = f"output folder '{self.out_dir}' holds rows of another configuration"
        advice = "pass overwrite=true to replace those rows, or choose another output_dir"
        if stored is not None:
            if stored.get("config_hash") == owner.config_hash:
                return
            config = stored.get("config")
            why = _describe_differences(owner.config, config) if isinstance(config, Mapping) else "its configuration is not known"
            raise FolderOwnedError(f"{where} ({stored.get('label')}; this run: {owner.label}); {why}; {advice}")
        for scenario_id, expected in row_hashes.items():
            found = self._stored_hash(scenario_id)
            if found is not None and found != expected:
                raise FolderOwnedError(
                    f"{where} (written without an owner file: {self.path(scenario_id).name} has config hash {found}; "
                    f"this run, {owner.label}, gives {expected}); {advice}"
                )

    def _stored_hash(self, scenario_id: str) -> Optional[str]:
        """:return: the config hash a row file names (None when absent or unreadable; no digest check)."""
        try:
            with open(self.path(scenario_id), "r", encoding="utf-8") as f:
                row = json.load(f)
        except (OSError, ValueError):
            return None
        found = row.get("config_hash") if isinstance(row, dict) else None
        return found if isinstance(found, str) else None

    def remove_rows(self) -> int:
        """Remove every row file (a JSON object with ``scenario_id`` and ``config_hash``); other files stay.

        :return: how many were removed.
        """
        removed = 0
        for path in self.out_dir.glob("*" + ROW_SUFFIX):
            try:
                with open(path, "r", encoding="utf-8") as f:
                    row = json.load(f)
            except (OSError, ValueError):
                continue  # not a row this package wrote: not ours to delete
            if isinstance(row, dict) and "scenario_id" in row and "config_hash" in row:
                path.unlink()
                removed += 1
        return removed

    def load_all(self) -> List[Dict[str, object]]:
        """:return: every intact row in the folder, sorted by scenario id (others warned about and skipped)."""
        rows = [self._load(path, None) for path in sorted(self.out_dir.glob("*" + ROW_SUFFIX))]
        return sorted((r for r in rows if r is not None), key=lambda r: str(r["scenario_id"]))
