"""BeTop edge topology: agent-agent braid-crossing labels ``e_ij`` from future trajectories.

Definition (the paper's "Topological formulation": each braid function maps a future into the
present local frame of agent ``i`` and keeps the lateral coordinate against time; ``e_ij`` is the
max over time of a segment-intersection indicator in that plane):

- *Lateral offset in i's frame*: the y-coordinate (left positive) of a future sample expressed in
  the frame whose origin is agent ``i``'s present position and whose x-axis is ``i``'s present
  heading. Both ``i``'s own future and ``j``'s future are expressed in that same frame (the
  authors do the same; the sign convention does not matter for a crossing). The frame's origin
  cancels in the lateral *difference* ``d_ij(t) = y_j(t) - y_i(t)``, so only ``i``'s present
  heading enters; this makes ``e_ij`` exactly invariant to translations and, up to rounding, to
  rotations of the scene, and asymmetric (``e_ji`` uses ``j``'s heading).
- *Crossing*: the strands of ``i`` and ``j`` in the (lateral, time) plane intersect. Two strands
  sampled at the same times cross on a step interval exactly when ``d_ij`` changes sign. Exact
  touches are handled with a dead band ``|d_ij| <= touch_tolerance``: a sample inside the band is
  on neither side, so a touch that returns to the side it came from is *not* a crossing and a
  passage through the band (``-, 0, +``) is one. Whether rounding puts a touching sample at
  ``+1e-16`` or ``-1e-16`` therefore never changes the label.
- *Where it counts* (``proximity_gate``): a step interval [t, t+1] is *active* for the pair when
  both agents are observed (valid and finite) at both ends and, by default (``"start"``, the
  authors' convention), within ``proximity`` metres of each other at its start sample t;
  ``"both"`` (stricter) asks for the bound at both ends. ``e_ij = 1`` when some maximal run of
  consecutive active intervals holds a sample strictly on each side; an inactive interval breaks
  the run, so a side change across an invalid step is never counted (the authors' mask did not
  do this).
- *Only movers* (``travel``): row ``i`` is all zero unless ``i`` travels more than ``min_travel``
  metres, so a parked car's heading does not define braids. By default (``"path"``, the
  authors') travel is the path length of the valid future: the summed length of the intervals
  whose two samples are both valid; ``"displacement"`` is the largest distance of a valid future
  sample from the present position. The diagonal is zero.

Only future samples enter (the present sample is the frame, not part of the strand), as in the
authors' label code. The present position of ``i`` is used for the travel test only.

Numerics: coordinates are shifted (in float64) to the scene's first valid future sample, after
which the pairwise work runs in float32 (about 1e-5 m of error at 100 m, far inside the touch
band), one scene at a time on the block (moving rows) x (observed columns) only, so the working
set stays in cache and padded slots cost nothing. The feature builder (``features/builder.py``)
builds the labels with this one implementation (its torch twin, which nothing else used, was
retired in 0.10.0).
"""

from __future__ import annotations

from typing import Tuple, cast

import numpy as np
import torch

DEFAULT_PROXIMITY = 20.0  # [m] the authors' pair-distance bound for counting an intertwine
DEFAULT_MIN_TRAVEL = 3.0  # [m] an agent that moves less has no braid of its own
DEFAULT_TOUCH_TOLERANCE = 1e-3  # [m] dead band around zero lateral difference (a "touch")
GATE_START = "start"  # the proximity bound at an interval's start sample (the authors')
GATE_BOTH = "both"  # ... at both of its samples (stricter)
PROXIMITY_GATES = (GATE_START, GATE_BOTH)
TRAVEL_PATH = "path"  # path length of the valid future (the authors')
TRAVEL_DISPLACEMENT = "displacement"  # largest distance from the present position
TRAVEL_MODES = (TRAVEL_PATH, TRAVEL_DISPLACEMENT)
# Names the label definition inside cache hashes: bump it whenever a default above changes what
# a label is, so that caches built with other labels are refused instead of mixed.
LABELS_VERSION = "braids-v2-start-gate-path-travel"


def _check_shapes(futures_shape: Tuple[int, ...], valid_shape: Tuple[int, ...], poses_shape: Tuple[int, ...]) -> None:
    if len(futures_shape) != 4 or futures_shape[-1] != 2:
        raise ValueError(f"futures must be [B, A, T, 2], got {tuple(futures_shape)}")
    if tuple(valid_shape) != tuple(futures_shape[:3]):
        raise ValueError(f"valid must be {tuple(futures_shape[:3])}, got {tuple(valid_shape)}")
    if tuple(poses_shape) != (futures_shape[0], futures_shape[1], 3):
        raise ValueError(f"present_poses must be {(futures_shape[0], futures_shape[1], 3)}, got {tuple(poses_shape)}")


def _check_params(proximity: float, min_travel: float, touch_tolerance: float, gate: str = GATE_START, travel: str = TRAVEL_PATH) -> None:
    if gate not in PROXIMITY_GATES:
        raise ValueError(f"proximity_gate must be one of {PROXIMITY_GATES}, got {gate!r}")
    if travel not in TRAVEL_MODES:
        raise ValueError(f"travel must be one of {TRAVEL_MODES}, got {travel!r}")
    if not proximity > 0:
        raise ValueError(f"proximity must be positive, got {proximity}")
    if not min_travel >= 0:
        raise ValueError(f"min_travel must be non-negative, got {min_travel}")
    if not touch_tolerance >= 0:
        raise ValueError(f"touch_tolerance must be non-negative, got {touch_tolerance}")


def _prepare_numpy(
    futures: np.ndarray, valid: np.ndarray, poses: np.ndarray, min_travel: float, travel: str = TRAVEL_PATH
) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Shared float64 preamble: masking, travel test, float32 coordinates near the scene.

    :return: fx, fy [B, A, T] float32 (NaN where unobserved), valid [B, A, T], cos, sin [B, A]
        float32, moving [B, A].
    """
    # components, not [..., 2] reductions: numpy reduces a length-2 axis slowly
    fx, fy = futures[..., 0], futures[..., 1]  # [B, A, T]
    valid = valid & np.isfinite(fx) & np.isfinite(fy)
    heading = np.where(np.isfinite(poses[..., 2]), poses[..., 2], 0.0)  # [B, A]
    invalid = ~valid
    if travel == TRAVEL_PATH:
        moving = path_length_numpy(fx, fy, valid) > min_travel  # [B, A]
    else:
        # in place: every [B, A, T] float64 temporary is ~0.7 MB that the allocator may map afresh
        disp2 = fx - poses[:, :, None, 0]
        disp2 *= disp2
        ey = fy - poses[:, :, None, 1]
        ey *= ey
        disp2 += ey
        np.copyto(disp2, -1.0, where=invalid)  # a NaN present pose stays NaN: its comparison is False
        moving = disp2.max(-1, initial=-1.0) > min_travel * min_travel  # [B, A]
    # float32 is exact enough once coordinates are relative to a point of the scene: its first
    # valid future sample (a plain copy, so every agent is shifted by the very same numbers)
    t = fx.shape[-1]
    first = np.argmax(valid.reshape(len(valid), -1), axis=-1)  # [B] first True (0 if none)
    batch = np.arange(len(fx))
    ref_x = np.nan_to_num(fx[batch, first // t, first % t], nan=0.0, posinf=0.0, neginf=0.0)  # [B]
    ref_y = np.nan_to_num(fy[batch, first // t, first % t], nan=0.0, posinf=0.0, neginf=0.0)
    # unobserved samples become NaN: every comparison with them is False, so they can never be
    # near, left or right, and no separate validity mask has to be applied to the pair arrays
    rx = (fx - ref_x[:, None, None]).astype(np.float32)
    np.copyto(rx, np.float32(np.nan), where=invalid)
    ry = (fy - ref_y[:, None, None]).astype(np.float32)
    np.copyto(ry, np.float32(np.nan), where=invalid)
    cos = np.cos(heading).astype(np.float32)
    sin = np.sin(heading).astype(np.float32)
    return rx, ry, valid, cos, sin, moving


def path_length_numpy(fx: np.ndarray, fy: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Path length of each valid future: the summed lengths of the intervals whose two samples are valid.

    :param fx: [..., T] x. :param fy: [..., T] y. :param valid: [..., T] bool (finite where True).
    :return: [...] float64 path length [m].
    """
    both = valid[..., 1:] & valid[..., :-1]
    seg = np.hypot(np.diff(fx, axis=-1), np.diff(fy, axis=-1))
    return np.where(both, seg, 0.0).sum(-1)


def path_length_torch(xy: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Torch :func:`path_length_numpy` (the loss uses it to leave non-movers' rows out).

    :param xy: [..., T, 2]. :param valid: [..., T] bool.
    :return: [...] path length [m] in xy's dtype.
    """
    both = valid[..., 1:] & valid[..., :-1]
    seg = (xy[..., 1:, :] - xy[..., :-1, :]).norm(dim=-1)
    return torch.where(both, seg, torch.zeros_like(seg)).sum(-1)


def _runs_with_both_sides_numpy(left: np.ndarray, right: np.ndarray, gate: np.ndarray) -> np.ndarray:
    """Exact run test for the few pairs the one-step flip test cannot decide.

    :param left: [K, T] samples strictly left. :param right: [K, T] strictly right.
    :param gate: [K, T-1] active intervals [t, t+1].
    :return: [K] True where one run of consecutive active intervals holds samples on both sides.
    """
    t = left.shape[-1]
    steps = np.arange(t, dtype=np.int32)
    # interval t ends a run that started after the last inactive interval; its samples are
    # [last_break + 1, t + 1]
    last_break = np.maximum.accumulate(np.where(gate, -1, steps[: t - 1]), axis=-1)
    last_left = np.maximum.accumulate(np.where(left, steps, -1), axis=-1)[:, 1:]
    last_right = np.maximum.accumulate(np.where(right, steps, -1), axis=-1)[:, 1:]
    return (gate & (np.minimum(last_left, last_right) > last_break)).any(-1)


def _block_sides(
    fx: np.ndarray,
    fy: np.ndarray,
    cos: np.ndarray,
    sin: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
    prox2: np.float32,
    tol: np.float32,
    gate: str,
    scratch: Tuple[np.ndarray, ...],
) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sides of one scene's (rows x cols) block, time-major, and their one-step flips.

    :param fx: [T, A] float32 future x (NaN where unobserved). :param fy: [T, A] future y.
    :param cos: [A] float32 cos of the present heading. :param sin: [A] its sine.
    :param rows: [R] agents i (movers). :param cols: [C] agents j (observed).
    :param prox2: squared proximity bound. :param tol: touch dead band.
    :param gate: where the proximity bound applies (``GATE_START`` / ``GATE_BOTH``).
    :param scratch: four flat float32 and six flat bool arrays of >= T x R x C elements, reused
        block after block (fresh ~350 kB arrays per operation go to and from the OS whenever the
        allocator maps such sizes, which costs more than the arithmetic); the results live in them.
    :return: left, right [T, R, C] bool (j strictly left / right of i at a sample that may belong
        to an active interval), near, side [T, R, C] bool (the pair is within the bound / the
        sample counts for a side) and flip [T-1, R, C] bool (the sides swap over an active interval).
    """
    shape = (fx.shape[0], len(rows), len(cols))
    n = shape[0] * shape[1] * shape[2]
    dx, dy, lateral, tmp, near, side, left, right, flip, flip2 = (buf[:n].reshape(shape) for buf in scratch)
    xr, yr = fx[:, rows], fy[:, rows]  # [T, R]
    xc, yc = fx[:, cols], fy[:, cols]  # [T, C]
    # the diagonal needs no mask: an agent's lateral offset from itself is exactly 0, a touch
    np.subtract(xc[:, None, :], xr[:, :, None], out=dx)  # [T, R(i), C(j)]  x_j - x_i
    np.subtract(yc[:, None, :], yr[:, :, None], out=dy)
    np.multiply(dy, cos[rows][None, :, None], out=lateral)  # y_j - y_i in i's present frame
    lateral -= np.multiply(dx, sin[rows][None, :, None], out=tmp)
    np.multiply(dx, dx, out=dx)
    np.multiply(dy, dy, out=dy)
    np.add(dx, dy, out=dx)  # squared pair distance (NaN where either sample is unobserved)
    np.less_equal(dx, prox2, out=near)
    if gate == GATE_START:
        # a sample counts for a side when both are observed (NaN compares False); the bound is
        # checked at each interval's start
        np.less_equal(dx, np.float32(np.inf), out=side)
    else:
        np.copyto(side, near)
    np.greater(lateral, tol, out=left)
    left &= side
    np.less(lateral, -tol, out=right)
    right &= side
    flip, flip2 = flip[:-1], flip2[:-1]
    np.logical_and(left[:-1], right[1:], out=flip)
    flip |= np.logical_and(right[:-1], left[1:], out=flip2)
    flip &= near[:-1]  # the interval's start is near (for "both" the sides already imply it)
    return left, right, near, side, flip


def _any_over_time(flags: np.ndarray) -> np.ndarray:
    """:param flags: [T, R, C] bool. :return: [R, C] bool, any over T.

    A bitwise OR of the bool bytes (each 0 or 1) is their logical OR, and numpy reduces uint8
    planes faster than bool ones."""
    return np.bitwise_or.reduce(flags.view(np.uint8), axis=0).view(bool)


def braid_labels(
    futures: np.ndarray,
    valid: np.ndarray,
    present_poses: np.ndarray,
    proximity: float = DEFAULT_PROXIMITY,
    min_travel: float = DEFAULT_MIN_TRAVEL,
    touch_tolerance: float = DEFAULT_TOUCH_TOLERANCE,
    proximity_gate: str = GATE_START,
    travel: str = TRAVEL_PATH,
) -> np.ndarray:
    """Agent-agent edge topology ``e_ij`` (see the module docstring for the exact definition).

    :param futures: [B, A, T, 2] future positions (any common frame).
    :param valid: [B, A, T] bool, True where a future sample is observed; non-finite samples are
        treated as invalid.
    :param present_poses: [B, A, 3] present (x, y, heading) of each agent in the same frame.
    :param proximity: [m] an interval counts only while the pair is at most this far apart.
    :param min_travel: [m] row i is zero unless i travels farther than this.
    :param touch_tolerance: [m] lateral differences within this band are touches, on neither side.
    :param proximity_gate: "start" (the bound at an interval's start, the authors') or "both".
    :param travel: "path" (path length of the valid future, the authors') or "displacement".
    :return: [B, A, A] bool, entry (b, i, j) = e_ij; the diagonal is False.
    """
    futures = np.asarray(futures, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    poses = np.asarray(present_poses, dtype=np.float64)
    _check_shapes(futures.shape, valid.shape, poses.shape)
    _check_params(proximity, min_travel, touch_tolerance, proximity_gate, travel)
    b, a, t, _ = futures.shape
    out = np.zeros((b, a, a), dtype=bool)
    if b == 0 or t < 2 or a < 2:
        return out
    fx, fy, valid, cos, sin, moving = _prepare_numpy(futures, valid, poses, min_travel, travel)
    observed = cast(np.ndarray, valid.any(-1))  # [B, A]; cast: a reduction of a 3-d array is an array
    # time-major per scene [B, T, A]: the reductions over time then combine whole [R, C] planes,
    # which numpy does far faster than reducing a short last axis
    fx_t, fy_t = np.ascontiguousarray(fx.transpose(0, 2, 1)), np.ascontiguousarray(fy.transpose(0, 2, 1))

    prox2, tol = np.float32(proximity * proximity), np.float32(touch_tolerance)
    # pairs the one-step flip test cannot decide, all scenes': (scene, i, j) and left / right
    # [U, T] and active intervals [U, T-1] each
    where_u, left_u, right_u, gate_u = [], [], [], []
    size = t * a * a
    scratch = tuple(np.empty(size, dtype=np.float32) for _ in range(4)) + tuple(np.empty(size, dtype=bool) for _ in range(6))
    for k in range(b):
        # only rows of movers and columns of observed agents can hold a 1: work on that block
        rows = np.nonzero(moving[k] & observed[k])[0]  # [R]
        cols = np.nonzero(observed[k])[0]  # [C]
        if len(rows) == 0 or len(cols) < 2:
            continue
        left, right, near, side, flip = _block_sides(fx_t[k], fy_t[k], cos[k], sin[k], rows, cols, prox2, tol, proximity_gate, scratch)
        crossed = _any_over_time(flip)  # [R, C]
        out[k, rows[:, None], cols[None, :]] = crossed
        # both sides seen but no one-step flip: a passage through the touch band, sides in
        # different runs, or sides only at far samples; those few pairs are decided exactly,
        # after the loop
        undecided = ~crossed & _any_over_time(left) & _any_over_time(right)
        if undecided.any():
            r, c = np.nonzero(undecided)  # row-major, as boolean indexing orders them
            where_u.append((np.full(len(r), k), rows[r], cols[c]))
            left_u.append(left[:, undecided].T)
            right_u.append(right[:, undecided].T)
            # interval [t, t+1] is active: near at its start, both ends counting for a side
            gate_u.append((near[:-1, undecided] & side[1:, undecided] & side[:-1, undecided]).T)
    if where_u:
        scene_u, i_u, j_u = (np.concatenate(parts) for parts in zip(*where_u))
        out[scene_u, i_u, j_u] = _runs_with_both_sides_numpy(np.concatenate(left_u), np.concatenate(right_u), np.concatenate(gate_u))
    return out
