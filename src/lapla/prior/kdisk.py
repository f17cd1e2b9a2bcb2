"""K-Disk: the flat action codebook of AutoVLA-style tokenizers (the baseline of the paper's
quantization table).

A token is one step's *local* motion: (dx, dy, dtheta) in the frame of the previous pose. The
codebook is built by k-disk clustering: visit the samples in random order, and make a sample a
new token when no existing token lies within radius ``delta`` of it; ``delta`` is bisected until
this gives exactly K tokens (a greedy disk cover of the motion space). The distance between
motions is the mean distance between the corners of a vehicle box moved by each of them, which
weighs heading change by the box size, as AutoVLA's contour distance does.

A trajectory is tokenized step by step, each step's motion replaced by its nearest token, and
decoded by chaining the tokens from a start pose: errors accumulate along the chain.
"""

from __future__ import annotations

import numpy as np

from lapla.data.bev import wrap_angle

BOX_LENGTH, BOX_WIDTH = 4.5, 2.0


def local_motions(poses: np.ndarray) -> np.ndarray:
    """(..., N+1, 3) poses -> (..., N, 3) per-step motion in the previous pose's frame."""
    d = poses[..., 1:, :2] - poses[..., :-1, :2]
    h = poses[..., :-1, 2]
    c, s = np.cos(h), np.sin(h)
    dx = c * d[..., 0] + s * d[..., 1]
    dy = -s * d[..., 0] + c * d[..., 1]
    return np.stack([dx, dy, wrap_angle(poses[..., 1:, 2] - h)], axis=-1)


def corners(motions: np.ndarray) -> np.ndarray:
    """(M, 3) motions -> (M, 8) flattened corners of the box they move (for corner distances)."""
    local = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]]) * [BOX_LENGTH, BOX_WIDTH]
    c, s = np.cos(motions[:, 2:3]), np.sin(motions[:, 2:3])
    x = motions[:, 0:1] + c * local[:, 0] - s * local[:, 1]
    y = motions[:, 1:2] + s * local[:, 0] + c * local[:, 1]
    return np.concatenate([x, y], axis=1)


def _nearest(points: np.ndarray, centres: np.ndarray, chunk: int = 8192) -> tuple[np.ndarray, np.ndarray]:
    """Index of and (corner-mean) distance to the nearest centre, for (M, 8) corner vectors."""
    idx, dist = np.empty(len(points), np.int64), np.empty(len(points))
    for s in range(0, len(points), chunk):
        p = points[s : s + chunk, None, :] - centres[None]
        d = np.linalg.norm(p.reshape(len(p), len(centres), 4, 2), axis=-1).mean(-1)
        idx[s : s + chunk] = d.argmin(1)
        dist[s : s + chunk] = d[np.arange(len(d)), idx[s : s + chunk]]
    return idx, dist


def _cover(points: np.ndarray, order: np.ndarray, delta: float, limit: int) -> list[int]:
    """Greedy disk cover in the given order; stops once it exceeds ``limit`` tokens."""
    tokens: list[int] = []
    centres = np.zeros((0, points.shape[1]))
    for i in order:
        if len(tokens):
            d = np.linalg.norm((centres - points[i]).reshape(len(centres), 4, 2), axis=-1).mean(-1)
            if d.min() <= delta:
                continue
        tokens.append(int(i))
        centres = points[tokens]
        if len(tokens) > limit:
            break
    return tokens


def fit_kdisk(motions: np.ndarray, size: int, seed: int = 0, max_samples: int = 20000, iters: int = 25) -> np.ndarray:
    """A (size, 3) codebook of local motions by k-disk clustering of (M, 3) motions."""
    rng = np.random.default_rng(seed)
    if len(motions) > max_samples:
        motions = motions[rng.choice(len(motions), max_samples, replace=False)]
    points = corners(motions)
    order = rng.permutation(len(points))
    low, high = 0.0, float(np.linalg.norm(points.max(0) - points.min(0)))
    best = None
    for _ in range(iters):
        delta = 0.5 * (low + high)
        tokens = _cover(points, order, delta, size)
        if len(tokens) > size:
            low = delta
        else:
            high = delta
            best = tokens
            if len(tokens) == size:
                break
    if best is None or len(best) < size:  # pad with the farthest-from-the-cover samples
        best = list(best or [order[0]])
        _, dist = _nearest(points, points[best])
        for i in np.argsort(-dist):
            if len(best) == size:
                break
            if i not in best:
                best.append(int(i))
    return motions[best].astype(np.float32)


def tokenize(motions: np.ndarray, codebook: np.ndarray) -> np.ndarray:
    """(..., N, 3) motions -> (..., N) token ids."""
    idx, _ = _nearest(corners(motions.reshape(-1, 3)), corners(codebook))
    return idx.reshape(motions.shape[:-1])


def decode(tokens: np.ndarray, codebook: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Chain tokens (..., N) from start poses (..., 3) -> poses (..., N, 3)."""
    motions = codebook[tokens]
    pose = np.array(start, np.float64, copy=True)
    out = []
    for t in range(motions.shape[-2]):
        c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
        m = motions[..., t, :]
        pose = np.stack(
            [
                pose[..., 0] + c * m[..., 0] - s * m[..., 1],
                pose[..., 1] + s * m[..., 0] + c * m[..., 1],
                wrap_angle(pose[..., 2] + m[..., 2]),
            ],
            axis=-1,
        )
        out.append(pose)
    return np.stack(out, axis=-2)
