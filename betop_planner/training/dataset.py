"""Torch dataset and sampler over a sharded feature cache, and the ego state-perturbation augmentation.

Shards are compressed as a whole, so reading samples in random order across the full cache
would decode a shard per sample. :class:`ShardGroupedSampler` instead shuffles the order of the
shards and then the samples inside a window of a few shards, all from a generator seeded by
``(seed, epoch)``: the same seed and epoch give the same order whatever the process, and the
dataset keeps only a few decoded shards in memory.

Keys the sampler yields are ``(epoch, index)`` pairs so that the augmentation draws its random
numbers from ``(seed, epoch, index)``: deterministic, and independent of DataLoader workers.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Callable, Dict, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from betop_planner.common.geometry import (
    rotate_vectors,
    to_global_poses,
    to_local_points,
    to_local_poses,
    wrap_angle,
)
from betop_planner.training.cache import CacheEmptyError, CacheReader, CacheUnion, ShardData

SampleKey = Union[int, Tuple[int, int]]  # global index, or (epoch, global index)
Transform = Callable[[Dict[str, np.ndarray], np.random.Generator], Dict[str, np.ndarray]]

EGO_SLOT = 0  # feature spec: agent slot 0 is ego
# feature spec layout of agent_history's last axis
_X, _Y, _COS, _SIN, _VX, _VY = 0, 1, 2, 3, 4, 5


class ShardedDataset(Dataset):
    """Map-style dataset over (a subset of the shards of) a cache.

    :param reader: an opened cache (or a union of caches).
    :param shards: shard positions to expose (default all), in this order.
    :param max_shards_in_memory: decoded shards kept (least recently used evicted).
    :param transform: optional ``(sample, rng) -> sample`` applied on read (augmentation).
    :param seed: seed of the transform's random numbers.
    """

    def __init__(
        self,
        reader: Union[CacheReader, CacheUnion],
        shards: Optional[Sequence[int]] = None,
        max_shards_in_memory: int = 8,
        transform: Optional[Transform] = None,
        seed: int = 0,
    ) -> None:
        self.reader = reader
        self.shards = list(range(reader.num_shards)) if shards is None else [int(s) for s in shards]
        if not self.shards:
            raise CacheEmptyError(f"dataset over cache {reader.root}: no shards selected")
        for s in self.shards:
            if not 0 <= s < reader.num_shards:
                raise IndexError(f"shard position {s} outside [0, {reader.num_shards}) of cache {reader.root}")
        self.shard_sizes = reader.shard_sizes[self.shards]  # [S]
        self._starts = np.concatenate([[0], np.cumsum(self.shard_sizes)]).astype(np.int64)  # [S+1]
        self.max_shards_in_memory = max(1, int(max_shards_in_memory))
        self.transform = transform
        self.seed = int(seed)
        self._loaded: "OrderedDict[int, ShardData]" = OrderedDict()

    def __len__(self) -> int:
        return int(self._starts[-1])

    def locate(self, index: int) -> Tuple[int, int]:
        """:param index: dataset index. :return: (position in ``self.shards``, index within that shard)."""
        if not 0 <= index < len(self):
            raise IndexError(f"sample index {index} outside [0, {len(self)})")
        pos = int(np.searchsorted(self._starts, index, side="right") - 1)
        return pos, index - int(self._starts[pos])

    def _shard(self, pos: int) -> ShardData:
        shard = self.shards[pos]
        if shard in self._loaded:
            self._loaded.move_to_end(shard)
            return self._loaded[shard]
        data = self.reader.load_shard(shard)
        self._loaded[shard] = data
        while len(self._loaded) > self.max_shards_in_memory:
            self._loaded.popitem(last=False)
        return data

    def __getitem__(self, key: SampleKey) -> Dict[str, np.ndarray]:
        epoch, index = (0, key) if isinstance(key, (int, np.integer)) else (int(key[0]), int(key[1]))
        pos, local = self.locate(int(index))
        sample = self._shard(pos).sample(local)
        if self.transform is not None:
            rng = np.random.default_rng([self.seed, epoch, int(index)])
            sample = self.transform(sample, rng)
        return sample

    def sample_id(self, index: int) -> Tuple[str, int]:
        """:param index: dataset index. :return: (scenario id, iteration) of that sample."""
        pos, local = self.locate(index)
        data = self._shard(pos)
        return str(data.scenario_ids[local]), int(data.iterations[local])


class ShardGroupedSampler(Sampler):
    """Deterministic shard-aware order: shuffle shards, then samples within windows of shards.

    :param shard_sizes: [S] samples per shard, in dataset order.
    :param seed: base seed.
    :param shuffle: False gives the plain sequential order.
    :param window_shards: shards whose samples are mixed together (the decoded-shard working set).
    :param with_epoch: yield ``(epoch, index)`` keys (for a dataset with a transform) instead of ints.
    """

    def __init__(
        self,
        shard_sizes: Union[Sequence[int], np.ndarray],
        seed: int = 0,
        shuffle: bool = True,
        window_shards: int = 4,
        with_epoch: bool = True,
    ) -> None:
        self.shard_sizes = np.asarray(shard_sizes, dtype=np.int64)
        self.starts = np.concatenate([[0], np.cumsum(self.shard_sizes)]).astype(np.int64)
        self.seed = int(seed)
        self.shuffle = bool(shuffle)
        self.window_shards = max(1, int(window_shards))
        self.with_epoch = bool(with_epoch)
        self.epoch = 0
        self._resume: Optional[Tuple[int, int]] = None  # (epoch, samples of it already trained on)
        self.rank, self.world_size, self.batch_size = 0, 1, 1

    def shard(self, rank: int, world_size: int, batch_size: int) -> None:
        """Yield one rank's part of each epoch (data-parallel training; Lightning's ``setup`` calls this).

        The epoch's order stays the single-process one. It is cut into global batches of
        ``world_size x batch_size`` samples, and rank r takes the r-th ``batch_size`` of each, so a
        step of ``world_size`` ranks sees the samples one process with the global batch would (the
        averaged gradients then match). The last, short global batch is split as evenly as the ranks
        allow; every sample is visited exactly once per epoch over all ranks. Only when it holds
        fewer samples than there are ranks, a rank left without one repeats the epoch's last sample
        (every rank must take the same number of steps).

        :param rank: this process's global rank.
        :param world_size: number of ranks.
        :param batch_size: per-rank batch size.
        """
        if not 0 <= rank < world_size or batch_size < 1:
            raise ValueError(f"shard: need 0 <= rank < world_size and batch_size >= 1, got {rank}, {world_size}, {batch_size}")
        self.rank, self.world_size, self.batch_size = int(rank), int(world_size), int(batch_size)

    def _rank_part(self, order: np.ndarray) -> np.ndarray:
        """:param order: [N] the epoch's order. :return: this rank's indices, in step order."""
        w, b = self.world_size, self.batch_size
        if w == 1:
            return order
        g = w * b
        full = len(order) // g
        head = order[: full * g].reshape(full, w, b)[:, self.rank].reshape(-1)  # [full * b]
        tail = order[full * g :]
        if len(tail) == 0:
            return head
        part = np.array_split(tail, w)[self.rank]
        return np.concatenate([head, part if len(part) else tail[-1:]])

    def set_epoch(self, epoch: int) -> None:
        """:param epoch: the epoch whose order the next iteration yields (Lightning calls this)."""
        self.epoch = int(epoch)

    def resume_at(self, epoch: int, consumed: int) -> None:
        """Make the next iteration over ``epoch`` start after its first ``consumed`` samples.

        A run resumed mid-epoch then trains on exactly the samples the interrupted epoch had left,
        in the same order; later epochs are whole again.

        :param epoch: the interrupted epoch.
        :param consumed: samples of its order already trained on (batches x batch size).
        """
        if consumed < 0:
            raise ValueError(f"resume_at: consumed must be >= 0, got {consumed}")
        self._resume = (int(epoch), int(consumed))

    def __len__(self) -> int:
        """:return: this rank's samples per epoch (all of them with one process)."""
        n = int(self.starts[-1])
        return n if self.world_size == 1 else len(self._rank_part(np.arange(n)))  # the one rule, on positions

    def order(self, epoch: int) -> np.ndarray:
        """:param epoch: epoch. :return: [N] dataset indices in the order of that epoch."""
        n_shards = len(self.shard_sizes)
        if not self.shuffle:
            return np.arange(int(self.starts[-1]), dtype=np.int64)
        rng = np.random.default_rng([self.seed, int(epoch)])
        shard_order = rng.permutation(n_shards)
        out: List[np.ndarray] = []
        for w in range(0, n_shards, self.window_shards):
            window = shard_order[w : w + self.window_shards]
            idx = np.concatenate([np.arange(self.starts[s], self.starts[s + 1]) for s in window])
            out.append(rng.permutation(idx))
        return np.concatenate(out) if out else np.zeros(0, dtype=np.int64)

    def __iter__(self) -> Iterator[SampleKey]:
        order = self._rank_part(self.order(self.epoch))
        if self._resume is not None and self._resume[0] == self.epoch:
            order = order[self._resume[1] :]
            self._resume = None
        if self.with_epoch:
            return iter([(self.epoch, int(i)) for i in order])
        return iter([int(i) for i in order])


def split_shards(num_shards: int, val_fraction: float, seed: int = 0) -> Tuple[List[int], List[int]]:
    """Split shard positions into train / val by whole shards (samples of a scenario stay together).

    :param num_shards: S.
    :param val_fraction: fraction of shards for validation, in [0, 1).
    :param seed: seed of the split.
    :return: (train shard positions, val shard positions), each sorted.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must lie in [0, 1), got {val_fraction}")
    if val_fraction == 0.0:
        return list(range(num_shards)), []
    if num_shards < 2:
        raise ValueError(f"cannot split {num_shards} shard(s) into train and val; build more shards or set val_cache_dir")
    n_val = min(num_shards - 1, max(1, int(round(val_fraction * num_shards))))
    perm = np.random.default_rng([seed, 7919]).permutation(num_shards)
    val = sorted(int(i) for i in perm[:n_val])
    train = sorted(int(i) for i in perm[n_val:])
    return train, val


def stack_collate(samples: Sequence[Dict[str, np.ndarray]]) -> Dict[str, torch.Tensor]:
    """Plain collation (stack every key) for tests and for the stand-in pipeline.

    :param samples: sample dicts with identical schemas.
    :return: key -> [B, ...] tensor.
    """
    return {k: torch.from_numpy(np.stack([np.asarray(s[k]) for s in samples])) for k in samples[0]}


@dataclass(frozen=True)
class StatePerturbation:
    """Random offsets of ego's present state, applied to a built sample (PlanTF-style augmentation).

    What is perturbed, exactly: with probability ``probability`` a pose offset
    (dx, dy, dheading) in ego's frame and a longitudinal speed offset dv are drawn uniformly
    from [-max, max]. The sample's frame is moved to the perturbed ego pose, so ego stays at the
    origin of the features:

    - every valid agent history state and future pose (``agent_history`` x, y, cos h, sin h,
      ``agent_future`` x, y, heading) and every valid map point (``map_points`` x, y, cos h,
      sin h) is re-expressed in the new frame; other agents' velocities are rotated into it;
    - ego's present velocity (slot 0, present step) is body-frame, so it keeps its direction
      and gains dv on its longitudinal component;
    - ego's future target is blended from the perturbed present back onto the expert future:
      the offset between the perturbed present and the expert present (in the new frame) is
      added to the first ``blend_steps`` future poses with a weight falling smoothly (cubic
      smoothstep) from 1 to 0, so the target starts at the perturbed state and rejoins the
      expert at ``blend_steps``; later poses are the expert's;
    - ``ego_pose`` (world pose of the frame origin) is updated to the perturbed pose;
    - masks, types, shapes and the topology labels (relations, frame-invariant) are unchanged;
      padded (masked) entries stay zero.

    :param probability: chance a sample is perturbed.
    :param max_longitudinal: [m] bound of dx.
    :param max_lateral: [m] bound of dy.
    :param max_heading: [rad] bound of dheading.
    :param max_speed: [m/s] bound of dv (the perturbed speed is clipped at 0).
    :param blend_steps: future steps over which ego's target rejoins the expert.
    """

    probability: float = 0.5
    max_longitudinal: float = 1.0
    max_lateral: float = 0.5
    max_heading: float = 0.15
    max_speed: float = 1.0
    blend_steps: int = 20

    def __post_init__(self) -> None:
        if not 0.0 <= self.probability <= 1.0:
            raise ValueError(f"StatePerturbation.probability must lie in [0, 1], got {self.probability}")
        for name in ("max_longitudinal", "max_lateral", "max_heading", "max_speed"):
            if getattr(self, name) < 0:
                raise ValueError(f"StatePerturbation.{name} must be >= 0, got {getattr(self, name)}")
        if self.blend_steps < 1:
            raise ValueError(f"StatePerturbation.blend_steps must be >= 1, got {self.blend_steps}")

    def __call__(self, sample: Dict[str, np.ndarray], rng: np.random.Generator) -> Dict[str, np.ndarray]:
        """:param sample: a sample dict (not modified). :param rng: random source. :return: the (maybe) perturbed sample."""
        if rng.random() >= self.probability:
            return sample
        bounds = np.array([self.max_longitudinal, self.max_lateral, self.max_heading])
        offset = rng.uniform(-bounds, bounds)  # [3] new origin in the old frame
        dv = float(rng.uniform(-self.max_speed, self.max_speed))
        return perturb_ego_state(sample, offset, dv, self.blend_steps)


def perturb_ego_state(sample: Dict[str, np.ndarray], offset: np.ndarray, speed_offset: float, blend_steps: int) -> Dict[str, np.ndarray]:
    """Move the sample's frame to ``offset`` (ego's perturbed present pose); see :class:`StatePerturbation`.

    :param sample: sample dict in the spec's layout.
    :param offset: [3] perturbed ego pose (x, y, heading) in the sample's current frame.
    :param speed_offset: [m/s] added to ego's present longitudinal speed.
    :param blend_steps: future steps over which ego's target rejoins the expert.
    :return: a new sample dict.
    """
    offset = np.asarray(offset, dtype=np.float64).reshape(3)
    out = dict(sample)

    hist = np.array(sample["agent_history"], dtype=np.float64)  # [A, H, 8]
    hmask = np.asarray(sample["agent_history_mask"], dtype=bool)  # [A, H]
    present = hmask.shape[1] - 1
    ego_velocity = hist[EGO_SLOT, present, [_VX, _VY]].copy()
    xy = to_local_points(hist[..., :2], offset)  # [A, H, 2]
    direction = rotate_vectors(hist[..., [_COS, _SIN]], -offset[2])  # [A, H, 2] (cos h, sin h) rotated
    vel = rotate_vectors(hist[..., [_VX, _VY]], -offset[2])  # [A, H, 2]
    new_hist = np.concatenate([xy, direction, vel, hist[..., 6:]], -1)  # [A, H, 8]
    if hmask[EGO_SLOT, present]:
        # ego now *is* at the perturbed pose: the origin of the new frame, heading along +x
        speed = max(0.0, ego_velocity[0] + speed_offset)
        new_hist[EGO_SLOT, present, [_X, _Y, _COS, _SIN, _VX, _VY]] = [0.0, 0.0, 1.0, 0.0, speed, ego_velocity[1]]
    out["agent_history"] = np.where(hmask[..., None], new_hist, hist).astype(sample["agent_history"].dtype)

    if "agent_future" in sample:
        fut = np.asarray(sample["agent_future"], dtype=np.float64)  # [A, F, 3]
        fmask = np.asarray(sample["agent_future_mask"], dtype=bool)  # [A, F]
        new_fut = to_local_poses(fut, offset)  # [A, F, 3]
        # ego's expert present in the new frame; the target is pulled from it onto the origin
        expert_present = to_local_poses(np.zeros((1, 3)), offset)[0]  # [3]
        n = min(blend_steps, fut.shape[1])
        u = np.arange(1, n + 1) / float(blend_steps)  # [n] in (0, 1]
        weight = 1.0 - (3.0 * u**2 - 2.0 * u**3)  # [n] smoothstep falling 1 -> 0
        correction = -expert_present  # [3] origin minus expert present
        new_fut[EGO_SLOT, :n] += weight[:, None] * correction[None, :]
        new_fut[..., 2] = wrap_angle(new_fut[..., 2])
        out["agent_future"] = np.where(fmask[..., None], new_fut, fut).astype(sample["agent_future"].dtype)

    if "map_points" in sample:
        pts = np.asarray(sample["map_points"], dtype=np.float64)  # [P, Q, 4]
        pmask = np.asarray(sample["map_points_mask"], dtype=bool)  # [P, Q]
        xy = to_local_points(pts[..., :2], offset)  # [P, Q, 2]
        direction = rotate_vectors(pts[..., 2:4], -offset[2])  # [P, Q, 2]
        new_pts = np.concatenate([xy, direction, pts[..., 4:]], -1)
        out["map_points"] = np.where(pmask[..., None], new_pts, pts).astype(sample["map_points"].dtype)

    if "ego_pose" in sample:
        ego_pose = np.asarray(sample["ego_pose"], dtype=np.float64).reshape(3)
        world = to_global_poses(offset.reshape(1, 3), ego_pose)[0]  # [3]
        out["ego_pose"] = world.astype(np.asarray(sample["ego_pose"]).dtype)
    return out
