"""Sharded feature cache: scenario logs -> built samples -> compressed shards + a JSON manifest.

Layout of a cache directory::

    manifest.json         format, feature-spec version, config hash, key schema, one entry per shard
    shard_00000.npz       a zip of .npy members (deflate), many samples each
    shard_00001.npz
    ...

A shard holds the samples of a fixed, consecutive group of scenarios (``scenarios_per_shard``), so
which shard a sample lands in depends only on the scenario list, never on the number of worker
processes. Inside a shard every key is stored *ragged* along its first axis: the trailing slots of
a sample that are entirely zero (padding of agents, polylines, ...) are cut off and the per-sample
kept lengths are stored beside it; the reader pads them back with zeros, so the round trip is
exact whatever the key means. Members are written with a fixed zip timestamp so the same inputs
give byte-identical shards (and therefore identical sha256 in the manifest).

Writes are atomic: a shard goes to a temporary name and is ``os.replace``-d into place, and the
manifest is rewritten (also tmp + replace) after every finished shard with ``complete: false`` and
once more at the end with ``complete: true``. A reader trusts only files the manifest lists and
checks each one's sha256 when it first reads it, so a half-written shard is never readable. A
rerun of :func:`build_cache` on the same directory skips shards whose file matches the manifest
and builds the rest, which makes an interrupted build resumable.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import logging
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from betop_planner.common.io import TMP_SUFFIX, atomic_write_bytes, sha256_file
from betop_planner.common.jobs import JobOptions, JobResult, run_jobs
from betop_planner.features.spec import FEATURE_SPEC_VERSION, FeatureSpec
from betop_planner.topology.braids import LABELS_VERSION

logger = logging.getLogger(__name__)

CACHE_FORMAT = "betop-cache-v1"
MANIFEST_NAME = "manifest.json"
SHARD_PATTERN = "shard_{:05d}.npz"
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # fixed member timestamp -> byte-identical shards
_LENGTHS_SUFFIX = ".__lengths"
_META_SCENARIO = "__scenario_id"
_META_ITERATION = "__iteration"
_MAX_ID_CHARS = 128
_CODECS = {"deflate": zipfile.ZIP_DEFLATED, "lzma": zipfile.ZIP_LZMA}

ScenarioKey = Union[int, str]  # a generator seed, or a scenario token of another source (nuPlan)
ScenarioRef = Tuple[str, ScenarioKey]  # (scenario type, seed or token)
LogFactory = Callable[[str, ScenarioKey], object]  # (scenario type, seed or token) -> ScenarioLog
SampleBuilder = Callable[[object, int], Dict[str, np.ndarray]]  # (ScenarioLog, iteration) -> sample


class CacheError(ValueError):
    """A cache directory cannot be used: the message names the file and what is wrong."""


class CacheCorruptError(CacheError):
    """A shard's bytes do not match the sha256 the manifest recorded, or it cannot be decoded."""


class CacheVersionError(CacheError):
    """The cache was written for another feature-spec version or cache format."""


class CacheEmptyError(CacheError):
    """The cache (or the part of it asked for) holds no samples."""


class CacheConfigError(CacheError):
    """An existing cache was built with a different configuration than the one asked to resume."""


@dataclass(frozen=True)
class CacheConfig:
    """How scenes are sampled from logs and grouped into shards.

    :param sample_every: take every k-th scenario iteration as a sample.
    :param first_iteration: first iteration sampled.
    :param last_iteration: one past the last iteration sampled; None = the log's iteration count.
    :param scenarios_per_shard: consecutive scenarios whose samples make up one shard.
    :param compression_level: zlib level of the shard members (0 = stored, 9 = smallest); deflate only.
    :param codec: ``deflate`` (fast) or ``lzma`` (~40 % smaller shards, ~3x slower to write).
    :param builder_id: names the sample builder in the config hash (e.g. its qualified name).
    """

    sample_every: int = 10
    first_iteration: int = 0
    last_iteration: Optional[int] = None
    scenarios_per_shard: int = 16
    compression_level: int = 6
    codec: str = "deflate"
    builder_id: str = "betop_planner.features.builder.build_sample"

    def __post_init__(self) -> None:
        if self.sample_every < 1:
            raise CacheError(f"CacheConfig.sample_every must be >= 1, got {self.sample_every}")
        if self.first_iteration < 0:
            raise CacheError(f"CacheConfig.first_iteration must be >= 0, got {self.first_iteration}")
        if self.last_iteration is not None and self.last_iteration <= self.first_iteration:
            raise CacheError(f"CacheConfig.last_iteration ({self.last_iteration}) must exceed first_iteration ({self.first_iteration})")
        if self.scenarios_per_shard < 1:
            raise CacheError(f"CacheConfig.scenarios_per_shard must be >= 1, got {self.scenarios_per_shard}")
        if not 0 <= self.compression_level <= 9:
            raise CacheError(f"CacheConfig.compression_level must lie in [0, 9], got {self.compression_level}")
        if self.codec not in _CODECS:
            raise CacheError(f"CacheConfig.codec must be one of {sorted(_CODECS)}, got '{self.codec}'")

    def iterations(self, num_iterations: int) -> range:
        """:param num_iterations: iterations of a log. :return: the iterations sampled from it."""
        stop = num_iterations if self.last_iteration is None else min(self.last_iteration, num_iterations)
        return range(self.first_iteration, stop, self.sample_every)


@dataclass(frozen=True)
class ShardTask:
    """Everything one worker needs to build one shard (picklable).

    :param root: cache directory.
    :param index: shard index.
    :param scenarios: the scenarios of this shard, in order.
    :param log_factory: (scenario type, seed) -> ScenarioLog.
    :param sample_builder: (ScenarioLog, iteration) -> sample dict.
    :param config: sampling / compression settings.
    """

    root: str
    index: int
    scenarios: Tuple[ScenarioRef, ...]
    log_factory: LogFactory
    sample_builder: SampleBuilder
    config: CacheConfig


def scenario_key(value: object) -> ScenarioKey:
    """:param value: second element of a scenario ref. :return: it as an int (a seed) or a str (a token)."""
    if isinstance(value, str):
        return value
    if isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)):
        return int(value)
    raise CacheError(f"a scenario ref's seed / token must be an int or a str, got {type(value).__name__} {value!r}")


def cache_config_hash(config: CacheConfig, spec: FeatureSpec, scenarios: Sequence[ScenarioRef]) -> str:
    """Hash of everything that determines a cache's contents (not the worker count, not the level).

    :param config: cache settings.
    :param spec: feature spec the builder uses.
    :param scenarios: scenario list in order.
    :return: hex sha256.
    """
    content = {
        "format": CACHE_FORMAT,
        "spec": dataclasses.asdict(spec),
        "sample_every": config.sample_every,
        "first_iteration": config.first_iteration,
        "last_iteration": config.last_iteration,
        "scenarios_per_shard": config.scenarios_per_shard,
        "builder_id": config.builder_id,
        "labels": LABELS_VERSION,
        "scenarios": [[str(t), scenario_key(s)] for t, s in scenarios],
    }
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()


# ---------------------------------------------------------------------------------------------
# Shard encoding
# ---------------------------------------------------------------------------------------------


def _kept_length(array: np.ndarray) -> int:
    """:param array: [S, ...] one sample's value of a key. :return: 1 + last slot that is not all zero."""
    if array.shape[0] == 0:
        return 0
    nonzero = array.reshape(array.shape[0], -1).any(axis=1)  # [S]
    idx = np.flatnonzero(nonzero)
    return int(idx[-1]) + 1 if len(idx) else 0


def schema_of(sample: Mapping[str, np.ndarray]) -> Dict[str, Dict[str, object]]:
    """:param sample: one sample. :return: key -> {"shape", "dtype"}."""
    return {k: {"shape": list(np.shape(v)), "dtype": np.asarray(v).dtype.str} for k, v in sorted(sample.items())}


def _set_member_level(info: zipfile.ZipInfo, level: Optional[int]) -> None:
    # ZipFile.open(info, "w") takes the level from the ZipInfo, not from the ZipFile
    if hasattr(zipfile.ZipInfo, "compress_level"):  # Python >= 3.13
        info.compress_level = level  # type: ignore[attr-defined]
    else:
        info._compresslevel = level  # type: ignore[attr-defined]


def encode_shard(
    samples: Sequence[Mapping[str, np.ndarray]],
    sample_ids: Sequence[Tuple[str, int]],
    compression_level: int = 6,
    codec: str = "deflate",
) -> bytes:
    """Encode samples with one schema into the bytes of a shard file.

    :param samples: sample dicts with identical keys, shapes and dtypes.
    :param sample_ids: (scenario id, iteration) of each sample.
    :param compression_level: zlib level (deflate).
    :param codec: ``deflate`` or ``lzma`` (both read back by ``np.load``'s zip reader).
    :return: the zip file's bytes.
    """
    if len(samples) != len(sample_ids):
        raise CacheError(f"{len(samples)} samples but {len(sample_ids)} sample ids")
    members: Dict[str, np.ndarray] = {
        _META_SCENARIO: np.array([s for s, _ in sample_ids], dtype=f"<U{_MAX_ID_CHARS}"),
        _META_ITERATION: np.array([i for _, i in sample_ids], dtype=np.int64),
    }
    if samples:
        schema = schema_of(samples[0])
        for key in schema:
            values = [np.asarray(s[key]) for s in samples]
            if values[0].ndim == 0:
                members[key] = np.stack(values)  # [N]
                continue
            lengths = np.array([_kept_length(v) for v in values], dtype=np.int32)  # [N]
            members[key] = np.concatenate([v[:n] for v, n in zip(values, lengths)], axis=0)  # [sum(n), ...]
            members[key + _LENGTHS_SUFFIX] = lengths
    buffer = io.BytesIO()
    if codec not in _CODECS:
        raise CacheError(f"unknown shard codec '{codec}'; choose one of {sorted(_CODECS)}")
    compression = _CODECS[codec]
    level: Optional[int] = compression_level
    if codec == "deflate" and compression_level == 0:
        compression, level = zipfile.ZIP_STORED, None
    elif codec == "lzma":
        level = None  # zipfile's LZMA has no level setting
    with zipfile.ZipFile(buffer, "w", compression=compression, compresslevel=level) as zf:
        for name, array in members.items():
            info = zipfile.ZipInfo(name + ".npy", date_time=_ZIP_DATE)
            info.compress_type = compression
            _set_member_level(info, level)
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


@dataclass(frozen=True)
class ShardData:
    """A decoded shard: ragged arrays plus offsets; :meth:`sample` pads one sample back.

    :param num_samples: N.
    :param arrays: key -> concatenated rows [sum(lengths), ...] (or [N] for scalar keys).
    :param lengths: key -> [N] rows kept per sample (absent for scalar keys).
    :param offsets: key -> [N] first row of each sample in ``arrays[key]``.
    :param schema: key -> {"shape", "dtype"} of one full sample.
    :param scenario_ids: [N] scenario id of each sample.
    :param iterations: [N] iteration of each sample.
    """

    num_samples: int
    arrays: Dict[str, np.ndarray]
    lengths: Dict[str, np.ndarray]
    offsets: Dict[str, np.ndarray]
    schema: Dict[str, Dict[str, Any]]
    scenario_ids: np.ndarray
    iterations: np.ndarray

    def sample(self, j: int) -> Dict[str, np.ndarray]:
        """:param j: index within the shard. :return: the full-size sample dict (fresh arrays)."""
        out: Dict[str, np.ndarray] = {}
        for key, info in self.schema.items():
            data = self.arrays[key]
            if key not in self.lengths:
                out[key] = np.array(data[j])
                continue
            start = int(self.offsets[key][j])
            n = int(self.lengths[key][j])
            full = np.zeros(info["shape"], dtype=np.dtype(info["dtype"]))
            full[:n] = data[start : start + n]
            out[key] = full
        return out


def decode_shard(data: bytes, schema: Mapping[str, Mapping[str, object]], name: str = "<shard>") -> ShardData:
    """Decode a shard file's bytes.

    :param data: file content.
    :param schema: key -> {"shape", "dtype"} from the manifest.
    :param name: file name for error messages.
    :return: the decoded shard.
    """
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            members = {k: z[k] for k in z.files}
    except Exception as exc:  # zipfile / numpy raise many types for damaged files
        raise CacheCorruptError(f"shard {name} cannot be decoded: {exc}") from exc
    if _META_ITERATION not in members:
        raise CacheCorruptError(f"shard {name} lacks its '{_META_ITERATION}' member")
    n = len(members[_META_ITERATION])
    arrays: Dict[str, np.ndarray] = {}
    lengths: Dict[str, np.ndarray] = {}
    if n:
        for key in schema:
            if key not in members:
                raise CacheCorruptError(f"shard {name} lacks key '{key}' listed in the manifest")
            arrays[key] = members[key]
            if key + _LENGTHS_SUFFIX in members:
                lengths[key] = members[key + _LENGTHS_SUFFIX]
    return ShardData(
        num_samples=n,
        arrays=arrays,
        lengths=lengths,
        offsets={k: np.concatenate([[0], np.cumsum(v)[:-1]]).astype(np.int64) for k, v in lengths.items()},
        schema={k: dict(v) for k, v in schema.items()},
        scenario_ids=members[_META_SCENARIO],
        iterations=members[_META_ITERATION],
    )


# ---------------------------------------------------------------------------------------------
# Building
# ---------------------------------------------------------------------------------------------


def _scenario_id(log: object, ref: ScenarioRef) -> str:
    return str(getattr(log, "scenario_id", f"{ref[0]}/{ref[1]}"))[:_MAX_ID_CHARS]


def build_shard(task: ShardTask) -> Dict[str, object]:
    """Build and atomically write one shard; runs in a worker process.

    Failures of the log factory or the builder are caught per scenario / sample and returned
    with their reason (never silently dropped); a sample whose keys or shapes differ from the
    shard's first sample counts as a failure too.

    :param task: what to build.
    :return: the shard's manifest entry.
    """
    cfg = task.config
    samples: List[Dict[str, np.ndarray]] = []
    ids: List[Tuple[str, int]] = []
    failures: List[Dict[str, object]] = []
    schema: Optional[Dict[str, Dict[str, object]]] = None
    for ref in task.scenarios:
        scenario_type, seed = str(ref[0]), scenario_key(ref[1])
        try:
            log = task.log_factory(scenario_type, seed)
        except Exception as exc:
            reason = f"{type(exc).__name__}: {exc}"
            logger.warning("scenario %s/%s failed to generate: %s", scenario_type, seed, reason)
            failures.append({"scenario": f"{scenario_type}/{seed}", "iteration": None, "reason": reason})
            continue
        sid = _scenario_id(log, (scenario_type, seed))
        for iteration in cfg.iterations(int(getattr(log, "num_iterations"))):
            try:
                sample = {k: np.asarray(v) for k, v in task.sample_builder(log, iteration).items()}
                this_schema = schema_of(sample)
                if schema is not None and this_schema != schema:
                    raise CacheError(f"sample keys / shapes differ from the shard's first sample: {_schema_diff(schema, this_schema)}")
            except Exception as exc:
                reason = f"{type(exc).__name__}: {exc}"
                logger.warning("sample %s@%d failed to build: %s", sid, iteration, reason)
                failures.append({"scenario": sid, "iteration": int(iteration), "reason": reason})
                continue
            schema = this_schema
            samples.append(sample)
            ids.append((sid, int(iteration)))
    data = encode_shard(samples, ids, cfg.compression_level, cfg.codec)
    path = Path(task.root) / SHARD_PATTERN.format(task.index)
    atomic_write_bytes(path, data)
    return {
        "index": task.index,
        "file": path.name,
        "num_samples": len(samples),
        "num_failed": len(failures),
        "sha256": hashlib.sha256(data).hexdigest(),
        "bytes": len(data),
        "scenarios": [f"{t}/{s}" for t, s in task.scenarios],
        "failures": failures,
        "schema": schema,
    }


def _schema_diff(expected: Mapping[str, object], found: Mapping[str, object]) -> List[str]:
    keys = sorted(set(expected) | set(found))
    return [f"{k}: {expected.get(k, '<absent>')} vs {found.get(k, '<absent>')}" for k in keys if expected.get(k) != found.get(k)]


def _write_manifest(root: Path, manifest: Dict[str, object]) -> None:
    atomic_write_bytes(root / MANIFEST_NAME, json.dumps(manifest, indent=1, sort_keys=True).encode())


def _merged_schema(entries: Sequence[Mapping[str, Any]]) -> Optional[Dict[str, Dict[str, object]]]:
    schema: Optional[Dict[str, Dict[str, object]]] = None
    for entry in entries:
        s = entry.get("schema")
        if s is None:
            continue
        if schema is None:
            schema = s
        elif s != schema:
            raise CacheError(f"shard {entry['file']} differs in keys / shapes from earlier shards: {_schema_diff(schema, s)}")
    return schema


def _shard_builder() -> Callable[[ShardTask], Dict[str, object]]:
    """:return: the job runner's worker for a shard task (a shard needs no state kept between tasks)."""
    return build_shard


def build_cache(
    root: Path,
    scenarios: Sequence[ScenarioRef],
    log_factory: LogFactory,
    sample_builder: SampleBuilder,
    config: CacheConfig = CacheConfig(),
    spec: FeatureSpec = FeatureSpec(),
    workers: int = 1,
    overwrite: bool = False,
) -> Dict[str, object]:
    """Build (or finish building) a sharded cache.

    :param root: cache directory (created).
    :param scenarios: (scenario type, seed) pairs; their order fixes the shard assignment.
    :param log_factory: (scenario type, seed) -> ScenarioLog; must be picklable when workers > 1.
    :param sample_builder: (ScenarioLog, iteration) -> sample dict, the spec already bound.
    :param config: sampling / shard settings.
    :param spec: the feature spec the builder uses (recorded in the manifest).
    :param workers: processes (the job runner's spawn pool, :mod:`betop_planner.common.jobs`); 1 builds in this process.
    :param overwrite: discard an existing cache built with another config instead of refusing.
    :return: the final manifest.
    :raises RunInterrupted: SIGINT / SIGTERM stopped the build; every shard finished before is in the
        manifest, so a rerun resumes from there.
    :raises Exception: the first (in shard order) of the errors that shard tasks raised, after every
        other shard was built and recorded (e.g. ``BrokenProcessPool`` when a worker process died).
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    scenarios = [(str(t), scenario_key(s)) for t, s in scenarios]
    if not scenarios:
        raise CacheEmptyError(f"build_cache({root}): the scenario list is empty")
    if workers < 1:
        raise CacheError(f"build_cache: workers must be >= 1, got {workers}")
    digest = cache_config_hash(config, spec, scenarios)
    for stale in root.glob(f"*{TMP_SUFFIX}"):  # leftovers of an interrupted write, never listed
        stale.unlink()
    groups = [tuple(scenarios[i : i + config.scenarios_per_shard]) for i in range(0, len(scenarios), config.scenarios_per_shard)]
    done: Dict[int, Dict[str, Any]] = {}
    manifest_path = root / MANIFEST_NAME
    if manifest_path.exists():
        old = _read_manifest_json(manifest_path)
        if old.get("config_hash") != digest:
            if not overwrite:
                raise CacheConfigError(
                    f"{manifest_path}: existing cache was built with config hash {old.get('config_hash')}, "
                    f"this build has {digest}; build into another folder (data.cache_dir=...) or delete this one"
                )
        else:
            for entry in old.get("shards", []):
                path = root / str(entry["file"])
                if path.exists() and sha256_file(path) == entry["sha256"]:
                    done[int(entry["index"])] = entry
    manifest: Dict[str, object] = {
        "format": CACHE_FORMAT,
        "feature_spec_version": spec.version,
        "feature_spec": dataclasses.asdict(spec),
        "config_hash": digest,
        "config": dataclasses.asdict(config),
        "num_scenarios": len(scenarios),
        "num_shards": len(groups),
        "complete": False,
    }

    def record(entry: Dict[str, Any]) -> None:
        done[int(entry["index"])] = entry
        shards = [done[i] for i in sorted(done)]
        manifest["shards"] = shards
        manifest["schema"] = _merged_schema(shards)
        manifest["num_samples"] = int(sum(int(e["num_samples"]) for e in shards))
        manifest["num_failed"] = int(sum(int(e["num_failed"]) for e in shards))
        manifest["complete"] = len(done) == len(groups)
        _write_manifest(root, manifest)

    todo = [ShardTask(str(root), i, group, log_factory, sample_builder, config) for i, group in enumerate(groups) if i not in done]
    if done:
        logger.info("cache %s: resuming, %d of %d shards already built", root, len(done), len(groups))
    if not todo:
        record(done[min(done)])
        return manifest

    def keep(result: JobResult[Dict[str, object]]) -> None:
        if result.value is not None:  # a failed shard stays out of the manifest: a rerun builds it
            record(result.value)

    results = run_jobs(_shard_builder, todo, JobOptions(workers=workers), on_result=keep)
    failed = [r for r in results if not r.ok]
    if failed:
        logger.warning("cache %s: %d of %d shard tasks failed; the first one's error follows", root, len(failed), len(todo))
        raise failed[0].exception if failed[0].exception is not None else CacheError(f"cache {root}: a shard task failed:\n{failed[0].error}")
    return manifest


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------


def _read_manifest_json(path: Path) -> Dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise CacheCorruptError(f"manifest {path} cannot be read as JSON: {exc}") from exc


class CacheReader:
    """Read access to a finished cache: O(1) open (one manifest read), sha256-checked shard loads.

    :param root: cache directory.
    :param expected_spec_version: the feature-spec version the caller works with.
    :param allow_incomplete: accept a manifest whose build has not finished (listed shards only).
    """

    def __init__(self, root: Path, expected_spec_version: str = FEATURE_SPEC_VERSION, allow_incomplete: bool = False) -> None:
        self.root = Path(root)
        path = self.root / MANIFEST_NAME
        if not path.is_file():
            raise CacheError(f"{path} does not exist: {self.root} is not a built cache (run build_cache first)")
        m = _read_manifest_json(path)
        if m.get("format") != CACHE_FORMAT:
            raise CacheVersionError(f"{path}: cache format '{m.get('format')}' is not '{CACHE_FORMAT}'")
        if m.get("feature_spec_version") != expected_spec_version:
            raise CacheVersionError(
                f"{path}: cache was built for feature spec '{m.get('feature_spec_version')}', "
                f"this code expects '{expected_spec_version}'; rebuild the cache"
            )
        if not m.get("complete") and not allow_incomplete:
            raise CacheError(
                f"{path}: the build is incomplete ({len(m.get('shards', []))} of {m.get('num_shards')} shards); "
                "rerun build_cache on this directory to finish it"
            )
        self.manifest = m
        self.shards: List[Dict[str, Any]] = [e for e in m.get("shards", []) if int(e["num_samples"]) > 0]
        if not self.shards:
            reasons = [f["reason"] for e in m.get("shards", []) for f in e.get("failures", [])][:3]
            raise CacheEmptyError(
                f"{path}: cache holds no samples ({m.get('num_failed', 0)} failed to build" + (f", e.g. {reasons}" if reasons else "") + ")"
            )
        self.schema: Dict[str, Dict[str, object]] = m["schema"]
        self.shard_sizes = np.array([int(e["num_samples"]) for e in self.shards], dtype=np.int64)  # [S]
        self._starts = np.concatenate([[0], np.cumsum(self.shard_sizes)]).astype(np.int64)  # [S+1]

    @property
    def num_samples(self) -> int:
        """:return: samples over all shards."""
        return int(self._starts[-1])

    @property
    def num_shards(self) -> int:
        """:return: shards holding at least one sample."""
        return len(self.shards)

    @property
    def feature_spec_version(self) -> str:
        """:return: the spec version the cache was built for."""
        return str(self.manifest["feature_spec_version"])

    def shard_start(self, shard: int) -> int:
        """:param shard: shard position. :return: global index of its first sample."""
        return int(self._starts[shard])

    def locate(self, index: int) -> Tuple[int, int]:
        """:param index: global sample index. :return: (shard position, index within the shard)."""
        if not 0 <= index < self.num_samples:
            raise IndexError(f"sample index {index} outside [0, {self.num_samples}) of cache {self.root}")
        shard = int(np.searchsorted(self._starts, index, side="right") - 1)
        return shard, index - int(self._starts[shard])

    def load_shard(self, shard: int) -> ShardData:
        """Read, verify and decode one shard.

        :param shard: shard position (0 .. num_shards-1).
        :return: the decoded shard.
        """
        entry = self.shards[shard]
        path = self.root / str(entry["file"])
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise CacheCorruptError(f"shard {path} listed in the manifest cannot be read: {exc}") from exc
        digest = hashlib.sha256(data).hexdigest()
        if digest != entry["sha256"]:
            raise CacheCorruptError(f"shard {path} is corrupt: sha256 {digest[:16]}... does not match the manifest's {str(entry['sha256'])[:16]}...")
        decoded = decode_shard(data, self.schema, str(path))
        if decoded.num_samples != int(entry["num_samples"]):
            raise CacheCorruptError(f"shard {path} holds {decoded.num_samples} samples, the manifest says {entry['num_samples']}")
        return decoded

    def summary(self) -> Dict[str, object]:
        """:return: a short description for checkpoints and model cards."""
        m = self.manifest
        return {
            "cache": str(self.root),
            "config_hash": m["config_hash"],
            "feature_spec_version": m["feature_spec_version"],
            "num_samples": self.num_samples,
            "num_failed": int(m.get("num_failed", 0)),
            "num_scenarios": int(m.get("num_scenarios", 0)),
            "num_shards": self.num_shards,
            "complete": bool(m.get("complete")),
            "feature_spec": dict(m.get("feature_spec", {})),
        }


class CacheUnion:
    """Several caches read as one: their shards in order (the first cache's, then the next's, ...).

    Training reads an expert cache and, beside it, e.g. a cache of recovery samples
    (``data.extra_cache_dirs``). The caches must share the feature spec and the sample schema.

    :param readers: opened caches, at least one.
    """

    def __init__(self, readers: Sequence[CacheReader]) -> None:
        if not readers:
            raise CacheEmptyError("CacheUnion needs at least one cache")
        first = readers[0]
        for other in readers[1:]:
            if other.manifest.get("feature_spec") != first.manifest.get("feature_spec"):
                raise CacheVersionError(f"{other.root}: its feature spec differs from {first.root}'s; the caches cannot be read together")
            if other.schema != first.schema:
                raise CacheVersionError(f"{other.root}: its sample schema differs from {first.root}'s; the caches cannot be read together")
        self.readers = list(readers)
        self.root = first.root
        self.schema = first.schema
        self._owner = [(r, s) for r in self.readers for s in range(r.num_shards)]  # shard position -> (reader, its shard)
        self.shard_sizes = np.concatenate([r.shard_sizes for r in self.readers])  # [S]

    @property
    def num_shards(self) -> int:
        """:return: shards over all caches."""
        return len(self._owner)

    @property
    def num_samples(self) -> int:
        """:return: samples over all caches."""
        return int(self.shard_sizes.sum())

    def load_shard(self, shard: int) -> ShardData:
        """:param shard: position in the union. :return: the decoded shard (checked by its own cache)."""
        reader, own = self._owner[shard]
        return reader.load_shard(own)

    def summary(self) -> Dict[str, object]:
        """:return: the first cache's summary; with more caches, also each one's and the totals."""
        out = dict(self.readers[0].summary())
        if len(self.readers) > 1:
            out["extra_caches"] = [{k: v for k, v in r.summary().items() if k != "feature_spec"} for r in self.readers[1:]]
            out["num_samples"] = self.num_samples
            out["num_shards"] = self.num_shards
        return out


def open_cache(root: Path, expected_spec_version: str = FEATURE_SPEC_VERSION) -> CacheReader:
    """:param root: cache directory. :param expected_spec_version: spec the caller uses. :return: a reader."""
    return CacheReader(root, expected_spec_version)
