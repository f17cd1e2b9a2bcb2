"""Open-loop nuScenes planning metrics: L2 and collision rate, exact to the official code.

Sources read (re-implemented here, nothing copied):

- **[UniAD]** ``OpenDriveLab/UniAD``,
  ``projects/mmdet3d_plugin/uniad/dense_heads/planning_head_plugin/planning_metrics.py``,
  class ``PlanningMetric`` (``evaluate_single_coll``, ``evaluate_coll``, ``compute_L2``,
  ``update``, ``compute``); its grid constants come from ``gen_dx_bx`` (the same function as
  ``OpenDriveLab/ST-P3``, ``stp3/utils/tools.py``).
- **[UniAD-occ]** ``OpenDriveLab/UniAD``, ``projects/mmdet3d_plugin/datasets/pipelines/
  occflow_label.py``, ``GenerateOccFlowLabels``: the occupancy the metric is fed (vehicles only,
  a future frame that does not exist is filled with 255 everywhere).
- **[ST-P3]** ``OpenDriveLab/ST-P3``, ``stp3/metrics.py`` (``PlanningMetric``, the same
  collision code), ``evaluate.py`` (one ``PlanningMetric(n_future=2k)`` per horizon k s, reported
  as ``value.mean()``), ``stp3/datas/NuscenesData.py`` (occupancy = vehicles or pedestrians).
- **[AutoVLA]** AutoVLA (``ucla-mobility/AutoVLA``; read from the stored mirrors
  ``CloudEngineHub/AutoVLA`` and ``ash-ding/AutoVLA``), ``tools/eval/nusc_eval.py`` (frame
  conversion, the two tables: "STP3's definition", ``value[:i + 1].mean()``, and "UniAD's
  definition", ``value[i]``) and ``tools/eval/planning_metrics.py`` (UniAD's class, unchanged).
- **[skimage]** ``scikit-image/scikit-image``, ``skimage/draw/_draw.pyx`` (``_polygon``) and
  ``skimage/_shared/geometry.pyx`` (``point_in_polygon``).

Pipeline: :func:`per_step` computes, once, per sample and future step (t = 1..6, 2 Hz) the L2
error and whether the ego footprint collides; :func:`summarize` reduces those arrays to the
UniAD convention (the value at t = 2, 4, 6), the ST-P3 convention (the mean of the per-step values
over t = 1..2k) and a third, separate option, "any collision within the horizon";
:func:`evaluate` does both and adds a best-of-N oracle block; :func:`flatten_metrics` gives stable
``open_loop/...`` keys. L2 is in metres, every collision rate in percent.

Frames and grids (:func:`to_uniad_frame`):

- Trajectories: the project's canonical frame is x forward, y left; the official metric takes
  x right, y forward (AutoVLA swaps the axes and negates the new x before calling it).
- Grid: in the official arrays the row index *grows forward* (row 0 is 50 m behind the ego) and
  the column index grows rightward: UniAD fills boxes with ``cv2.fillPoly`` at (x_right, y_fwd)
  pixel coordinates and the metric indexes ``segmentation[t, fwd_index, right_index]``. The
  project's grids (:mod:`lapla.data.bev`) use exactly this layout, so they go in unchanged.

Where the official code differs from the issue's wording, this module follows the code:

1. *Truncation.* The official code truncates the **sum** (footprint cell + waypoint offset in
   cells) with ``astype(np.int32)``, not the offset alone. The footprint cells are near the grid
   centre, so the sum is positive and the shift is effectively ``floor(offset)``: a waypoint
   0.04 m to the negative side of an axis shifts the footprint one cell, 0.04 m to the positive
   side does not. (Truncating the offset alone would shift neither.)
2. *Half-cell index.* The official index is ``(v - bx) / dx`` with ``bx = -49.75``, the centre of
   the first cell, not its edge; every index it uses is therefore half a cell off the cell that
   contains the point in :mod:`lapla.data.bev`'s convention (e.g. a point 10 m ahead reads row
   119, which covers [9.5, 10) m). Reproduced as is.
3. *Clipping.* Footprint cells that leave the grid are clamped to the border row/column (not
   dropped), so a waypoint beyond 50 m checks the border cells.
4. *float32.* The official code runs on float32 tensors; waypoints are rounded to float32 before
   they are turned into cell indices, so boundary cases agree bit for bit. L2 is computed in
   float64 (it differs from the float32 result only in the last digits).
5. *ST-P3 geometry.* ST-P3's own grid has its columns growing *leftward* and it negates the
   trajectory's x to match, a mirror of UniAD's arrangement; because of the truncation, a mirrored
   footprint can differ by one column for waypoints that are not on a cell boundary. One per-step
   core serves both conventions here (the issue's requirement, and what AutoVLA does: both of its
   tables come from UniAD's class), so the "stp3" block is ST-P3's *reduction* over UniAD's
   geometry. ST-P3's L2 has no mask (its dataset keeps only complete futures); the mask is
   applied here, which is identical whenever every step is valid. ST-P3's occupancy includes
   pedestrians: pass it as ``occupancy_stp3`` to :func:`evaluate`.
6. *Missing frames.* The official metric has no notion of a missing frame beyond the occupancy
   itself: a frame full of 255 (or any non-zero value) makes both footprints collide, so the step
   is excluded from the numerator and stays in the denominator. ``gt_mask`` only affects L2.
7. *Not reproduced:* UniAD's point-collision counter ``obj_col`` (the centre cell only); the
   papers report the footprint rate ``obj_box_col``, which is what ``collision`` is here.

Best-of-N (:func:`oracle_select`): AutoVLA's stored evaluation scores one trajectory per sample;
the oracle selector follows the issue: per sample, the candidate with the lowest mean L2 over
valid steps (the first such candidate on ties; candidate 0 when no step is valid).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping

import numpy as np

from lapla.data.schema import GRID_RESOLUTION, GRID_SIZE

N_FUTURE = 6  # future steps evaluated, 0.5 s apart
STEP_SECONDS = 0.5
HORIZON_STEPS = {1: 2, 2: 4, 3: 6}  # horizon (s) -> number of steps
BOUND = GRID_SIZE * GRID_RESOLUTION / 2  # 50 m
BX = -BOUND + GRID_RESOLUTION / 2  # gen_dx_bx: lower bound + half a cell = -49.75
EGO_LENGTH = 4.084  # official ``H``
EGO_WIDTH = 1.85  # official ``W``
EGO_CENTRE_AHEAD = 0.5  # the footprint's centre is this far ahead of the waypoint

try:  # the official rasteriser, when installed
    from skimage.draw import polygon as _skimage_polygon
except ImportError:  # pragma: no cover - depends on the environment
    _skimage_polygon = None


# ---------------------------------------------------------------------------------------------
# Frames and grids
# ---------------------------------------------------------------------------------------------


def to_uniad_frame(xy_canonical) -> np.ndarray:
    """Canonical (x forward, y left) points (..., 2) -> the official metric's frame (x right,
    y forward), metres: ``(x, y) -> (-y, x)``.

    Mirrors [AutoVLA] ``tools/eval/nusc_eval.py``, which swaps the two axes of its (forward,
    left) trajectories and negates the new first axis before calling UniAD's ``PlanningMetric``.
    (UniAD's ``update`` negates x and ``evaluate_coll`` negates it back, so the collision code
    sees exactly this frame.)"""
    xy = np.asarray(xy_canonical, dtype=np.float64)
    if xy.ndim == 0 or xy.shape[-1] != 2:
        raise ValueError(f"to_uniad_frame: expected points of shape (..., 2), got {xy.shape}")
    out = np.empty_like(xy)
    out[..., 0] = -xy[..., 1]
    out[..., 1] = xy[..., 0]
    return out


def point_cell(xy_canonical) -> np.ndarray:
    """Canonical points (..., 2) -> the (row, col) the official code indexes for a point, (..., 2)
    int64, in the official (= the project's) layout.

    Mirrors the centre-cell lookup of [UniAD] ``evaluate_coll``: ``((v - bx) / dx)`` truncated
    toward zero (torch ``.long()``), forward -> row, rightward -> column. Indices may fall outside
    [0, G) (the official code skips those points)."""
    u = to_uniad_frame(xy_canonical).astype(np.float32).astype(np.float64)
    row = np.trunc((u[..., 1] - BX) / GRID_RESOLUTION).astype(np.int64)
    col = np.trunc((u[..., 0] - BX) / GRID_RESOLUTION).astype(np.int64)
    return np.stack([row, col], axis=-1)


def split_occupancy(occupancy_channels) -> tuple[np.ndarray, np.ndarray]:
    """The project's per-step occupancy (..., 2, G, G) (channel 0 vehicles, 1 pedestrians; see
    :mod:`lapla.data.schema`) -> (vehicles, vehicles or pedestrians), each (..., G, G) bool: the
    UniAD/AutoVLA variant's occupancy ([UniAD-occ] ``only_vehicle=True``) and ST-P3's
    ([ST-P3] ``evaluate.py``: ``logical_or(segmentation, pedestrian)``)."""
    occ = np.asarray(occupancy_channels)
    if occ.ndim < 3 or occ.shape[-3] != 2:
        raise ValueError(f"split_occupancy: expected shape (..., 2, G, G), got {occ.shape}")
    vehicles = occ[..., 0, :, :] != 0
    return vehicles, vehicles | (occ[..., 1, :, :] != 0)


# ---------------------------------------------------------------------------------------------
# The ego footprint
# ---------------------------------------------------------------------------------------------


def _point_in_polygon(xp: np.ndarray, yp: np.ndarray, x: float, y: float) -> int:
    """Where (x, y) lies relative to the polygon (xp, yp): 0 outside, 1 inside, 2 on a vertex,
    3 on an edge. The crossing-number test of [skimage] ``point_in_polygon`` (O'Rourke,
    *Computational Geometry in C*, ch. 7): right- and left-going ray crossings of every edge that
    straddles the point's horizontal line, vertices within 1e-12."""
    eps = 1e-12
    n = len(xp)
    x1, y1 = xp[n - 1] - x, yp[n - 1] - y
    right = left = 0
    for i in range(n):
        x0, y0 = xp[i] - x, yp[i] - y
        if -eps < x0 < eps and -eps < y0 < eps:
            return 2
        if (y0 > 0) != (y1 > 0) and (x0 * y1 - x1 * y0) / (y1 - y0) > 0:
            right += 1
        if (y0 < 0) != (y1 < 0) and (x0 * y1 - x1 * y0) / (y1 - y0) < 0:
            left += 1
        x1, y1 = x0, y0
    if (right & 1) != (left & 1):
        return 3
    return 1 if right & 1 else 0


def _polygon_fallback(r, c) -> tuple[np.ndarray, np.ndarray]:
    """The integer (row, col) points inside or on the polygon with vertex rows ``r`` and columns
    ``c``, row-major: [skimage] ``_polygon`` with ``shape=None`` (scan the bounding box from
    ``int(max(0, min))`` to ``ceil(max)`` and keep every point the test does not call outside)."""
    r = np.atleast_1d(np.asarray(r, np.float64))
    c = np.atleast_1d(np.asarray(c, np.float64))
    rr, cc = [], []
    for ri in range(int(max(0, r.min())), int(np.ceil(r.max())) + 1):
        for ci in range(int(max(0, c.min())), int(np.ceil(c.max())) + 1):
            if _point_in_polygon(c, r, float(ci), float(ri)):
                rr.append(ri)
                cc.append(ci)
    return np.array(rr, dtype=np.intp), np.array(cc, dtype=np.intp)


def _polygon(r, c) -> tuple[np.ndarray, np.ndarray]:
    if _skimage_polygon is not None:
        return _skimage_polygon(np.asarray(r, np.float64), np.asarray(c, np.float64))
    return _polygon_fallback(r, c)


@functools.lru_cache(maxsize=1)
def _footprint() -> np.ndarray:
    # Corners as (forward, lateral), metres, in [UniAD] evaluate_single_coll's order.
    back, front = -EGO_LENGTH / 2 + EGO_CENTRE_AHEAD, EGO_LENGTH / 2 + EGO_CENTRE_AHEAD
    half_w = EGO_WIDTH / 2
    corners = np.array([[back, half_w], [front, half_w], [front, -half_w], [back, -half_w]])
    cells = (corners - BX) / GRID_RESOLUTION
    rr, cc = _polygon(cells[:, 0], cells[:, 1])  # rows along the forward axis
    out = np.stack([rr, cc], axis=-1).astype(np.int64)
    out.flags.writeable = False
    return out


def ego_footprint_cells() -> np.ndarray:
    """The ego footprint as (K, 2) official-layout (row, col) cells with the waypoint at the
    origin: an axis-aligned 4.084 m x 1.85 m box centred 0.5 m ahead, rasterised once as in
    [UniAD] ``evaluate_single_coll`` (corners minus ``bx``, over ``dx``, ``polygon(rows, cols)``
    with rows on the forward axis). K = 32: rows 97..104 and columns 98..101, row-major. Uses
    skimage when installed, else the same rasterisation (:func:`_polygon_fallback`)."""
    return _footprint().copy()


def _footprint_collides(traj_uniad: np.ndarray, occ_uniad: np.ndarray) -> np.ndarray:
    """(S, T, 2) waypoints in the official frame and (S, T, G, G) official-layout occupancy ->
    (S, T) bool: some footprint cell is non-zero. [UniAD] ``evaluate_single_coll``: the footprint
    cells plus the waypoint in cells (float32 / dx, added in float64), truncated, clipped to the
    grid, looked up with ``np.any``."""
    s, t = traj_uniad.shape[:2]
    rc = _footprint()
    v = traj_uniad.astype(np.float32).astype(np.float64) / GRID_RESOLUTION
    rows = rc[:, 0] + v[..., 1:2]  # (S, T, K): forward offset moves rows
    cols = rc[:, 1] + v[..., 0:1]  # rightward offset moves columns
    # Clamp before the cast (avoids int overflow on absurd inputs; same result after clipping).
    rows = np.clip(np.clip(rows, -1.0, GRID_SIZE).astype(np.int64), 0, GRID_SIZE - 1)
    cols = np.clip(np.clip(cols, -1.0, GRID_SIZE).astype(np.int64), 0, GRID_SIZE - 1)
    hit = occ_uniad[np.arange(s)[:, None, None], np.arange(t)[None, :, None], rows, cols]
    return np.any(hit != 0, axis=-1)


# ---------------------------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------------------------


def _as_float(name: str, a, shape: tuple) -> np.ndarray:
    arr = np.asarray(a)
    if arr.dtype.kind not in "biuf":
        raise ValueError(f"{name}: expected a numeric array, got dtype {arr.dtype} with shape {arr.shape}")
    if arr.shape != shape:
        want = "(" + ", ".join(str(d) for d in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(
            f"{name}: non-finite value (NaN or inf) at index {tuple(int(i) for i in bad)}, shape {arr.shape}"
        )
    return arr


def check_inputs(pred_xy, gt_xy, gt_mask, occupancy, candidates=None, occupancy_stp3=None) -> dict:
    """Validate the metric inputs; return them as arrays (pred_xy, gt_xy, candidates float64,
    gt_mask bool, occupancies unchanged). Raises ValueError naming the array and its shape."""
    pred = np.asarray(pred_xy)
    if pred.ndim != 3 or pred.shape[1:] != (N_FUTURE, 2) or pred.shape[0] < 1:
        raise ValueError(f"pred_xy: expected shape (S, {N_FUTURE}, 2) with S >= 1, got {pred.shape}")
    s = pred.shape[0]
    out = {"pred_xy": _as_float("pred_xy", pred, (s, N_FUTURE, 2))}
    out["gt_xy"] = _as_float("gt_xy", gt_xy, (s, N_FUTURE, 2))
    mask = _as_float("gt_mask", gt_mask, (s, N_FUTURE))
    if not np.isin(mask, (0.0, 1.0)).all():
        raise ValueError(
            f"gt_mask: values must be 0/1 (or bool), got {np.unique(mask)[:5].tolist()}..., shape {mask.shape}"
        )
    out["gt_mask"] = mask.astype(bool)
    for name, occ in (("occupancy", occupancy), ("occupancy_stp3", occupancy_stp3)):
        if occ is None:
            out[name] = None
            continue
        occ = np.asarray(occ)
        want = (s, N_FUTURE, GRID_SIZE, GRID_SIZE)
        if occ.shape != want:
            raise ValueError(
                f"{name}: expected shape (S, {N_FUTURE}, {GRID_SIZE}, {GRID_SIZE}) with S = {s}, got {occ.shape}"
            )
        if occ.dtype.kind not in "biuf":
            raise ValueError(f"{name}: expected a numeric array, got dtype {occ.dtype} with shape {occ.shape}")
        if occ.dtype.kind == "f" and not np.isfinite(occ).all():
            raise ValueError(f"{name}: non-finite value (NaN or inf), shape {occ.shape}")
        out[name] = occ
    if candidates is None:
        out["candidates"] = None
    else:
        cand = np.asarray(candidates)
        if cand.ndim != 4 or cand.shape[0] != s or cand.shape[1] < 1 or cand.shape[2:] != (N_FUTURE, 2):
            raise ValueError(f"candidates: expected shape (S, N, {N_FUTURE}, 2) with S = {s}, N >= 1, got {cand.shape}")
        out["candidates"] = _as_float("candidates", cand, cand.shape)
    return out


# ---------------------------------------------------------------------------------------------
# The per-step core and its reductions
# ---------------------------------------------------------------------------------------------


def per_step(pred_xy, gt_xy, gt_mask, occupancy) -> dict:
    """Per sample and future step, computed once for every convention.

    Inputs: ``pred_xy``, ``gt_xy`` (S, 6, 2) canonical frame (x forward, y left), metres;
    ``gt_mask`` (S, 6) 0/1 or bool, whether the GT waypoint exists; ``occupancy`` (S, 6, G, G),
    non-zero = occupied (a missing frame is all non-zero, e.g. 255), in the UniAD layout (the
    project's, :mod:`lapla.data.bev`; UniAD's saved ``segmentation`` goes in as is).

    Returns ``l2`` (S, 6) float, metres, 0 where the GT step is masked ([UniAD] ``compute_L2``:
    the squared error times the mask, then the root); ``collision`` (S, 6) bool: the predicted
    footprint hits an occupied cell and the GT footprint does not ([UniAD] ``evaluate_coll``,
    ``obj_box_col``); ``gt_collision`` (S, 6) bool: the GT footprint hits (those steps never count
    as collisions, but stay in the denominator); ``valid`` (S, 6) bool: the mask."""
    x = check_inputs(pred_xy, gt_xy, gt_mask, occupancy)
    pred, gt, mask = x["pred_xy"], x["gt_xy"], x["gt_mask"]
    occ = x["occupancy"]
    l2 = np.sqrt((((pred - gt) ** 2) * mask[..., None]).sum(axis=-1))
    pred_hit = _footprint_collides(to_uniad_frame(pred), occ)
    gt_hit = _footprint_collides(to_uniad_frame(gt), occ)
    return {"l2": l2, "collision": pred_hit & ~gt_hit, "gt_collision": gt_hit, "valid": mask}


def _per_step_rates(steps: Mapping) -> dict:
    l2 = np.asarray(steps["l2"], np.float64)
    if l2.ndim != 2 or l2.shape[1] != N_FUTURE or l2.shape[0] < 1:
        raise ValueError(f"steps['l2']: expected shape (S, {N_FUTURE}) with S >= 1, got {l2.shape}")
    for key in ("collision", "gt_collision", "valid"):
        if np.shape(steps[key]) != l2.shape:
            raise ValueError(f"steps[{key!r}]: expected shape {l2.shape}, got {np.shape(steps[key])}")
    total = l2.shape[0]  # every evaluated sample, masked steps included ([UniAD] compute)
    return {
        "num_samples": total,
        "l2": l2.sum(axis=0) / total,
        "collision": 100.0 * np.asarray(steps["collision"], bool).sum(axis=0) / total,
        "gt_collision": 100.0 * np.asarray(steps["gt_collision"], bool).sum(axis=0) / total,
        "valid_fraction": np.asarray(steps["valid"], bool).sum(axis=0) / total,
    }


def _block(l2_at: dict, col_at: dict) -> dict:
    out = {}
    for name, at in (("l2", l2_at), ("collision", col_at)):
        for k in HORIZON_STEPS:
            out[f"{name}_{k}s"] = float(at[k])
        out[f"{name}_avg"] = float(np.mean([at[k] for k in HORIZON_STEPS]))
    return out


def uniad_convention(l2_t, col_t) -> dict:
    """UniAD's reporting: the per-step value at t = 2, 4, 6 (1 s, 2 s, 3 s); "avg" is their mean
    ([UniAD] ``compute`` per step; AutoVLA's "UniAD's definition" table, ``value[i]``)."""
    return _block(
        {k: l2_t[n - 1] for k, n in HORIZON_STEPS.items()}, {k: col_t[n - 1] for k, n in HORIZON_STEPS.items()}
    )


def stp3_convention(l2_t, col_t) -> dict:
    """ST-P3's reporting: at k s, the mean of the per-step values over t = 1..2k ([ST-P3]
    ``evaluate.py``: ``PlanningMetric(n_future=2k)``, ``value.mean()``; AutoVLA's "STP3's
    definition", ``value[:i + 1].mean()``); "avg" is the mean of the three."""
    return _block(
        {k: np.mean(l2_t[:n]) for k, n in HORIZON_STEPS.items()},
        {k: np.mean(col_t[:n]) for k, n in HORIZON_STEPS.items()},
    )


def any_collision_convention(collision) -> dict:
    """A third option, neither UniAD's nor ST-P3's: the percentage of samples with at least one
    (counted, i.e. GT-excluded) collision among steps 1..2k; "avg" is the mean of the three."""
    coll = np.asarray(collision, bool)
    rates = {k: 100.0 * coll[:, :n].any(axis=1).mean() for k, n in HORIZON_STEPS.items()}
    out = {f"collision_{k}s": float(v) for k, v in rates.items()}
    out["collision_avg"] = float(np.mean(list(rates.values())))
    return out


def summarize(steps: Mapping) -> dict:
    """Reduce :func:`per_step`'s arrays. Per-step rates are sums over samples divided by the
    number of samples (L2 in metres, collisions in %), then:

    - ``uniad``: :func:`uniad_convention`; ``stp3``: :func:`stp3_convention`, each with
      ``l2_1s, l2_2s, l2_3s, l2_avg, collision_1s, collision_2s, collision_3s, collision_avg``;
    - ``any_collision``: :func:`any_collision_convention` (``collision_1s .. collision_avg``);
    - ``per_step``: lists of 6: ``l2``, ``collision``, ``gt_collision`` (%), ``valid_fraction``;
    - ``num_samples``."""
    rates = _per_step_rates(steps)
    return {
        "num_samples": int(rates["num_samples"]),
        "uniad": uniad_convention(rates["l2"], rates["collision"]),
        "stp3": stp3_convention(rates["l2"], rates["collision"]),
        "any_collision": any_collision_convention(steps["collision"]),
        "per_step": {k: [float(v) for v in rates[k]] for k in ("l2", "collision", "gt_collision", "valid_fraction")},
    }


# ---------------------------------------------------------------------------------------------
# Best-of-N and the whole evaluation
# ---------------------------------------------------------------------------------------------


def oracle_index(candidates, gt_xy, gt_mask) -> np.ndarray:
    """(S,) index of the candidate with the lowest mean L2 over the sample's valid steps (the
    first on ties; 0 when the sample has no valid step)."""
    gt = np.asarray(gt_xy, np.float64)
    mask = np.asarray(gt_mask).astype(bool)
    cand = np.asarray(candidates, np.float64)
    err = np.linalg.norm(cand - gt[:, None], axis=-1)  # (S, N, 6)
    m = mask[:, None, :]
    mean = np.where(m, err, 0.0).sum(axis=-1) / np.maximum(m.sum(axis=-1), 1)
    return np.argmin(mean, axis=1)


def oracle_select(candidates, gt_xy, gt_mask) -> np.ndarray:
    """Best-of-N with the oracle selector (AutoVLA's best-of-N protocol, N = 20 there): (S, N, 6,
    2) candidates -> (S, 6, 2), per sample the candidate of :func:`oracle_index`."""
    x = check_inputs(np.asarray(gt_xy), gt_xy, gt_mask, None, candidates=candidates)
    idx = oracle_index(x["candidates"], x["gt_xy"], x["gt_mask"])
    return x["candidates"][np.arange(len(idx)), idx]


def evaluate(pred_xy, gt_xy, gt_mask, occupancy, candidates=None, *, occupancy_stp3=None) -> dict:
    """:func:`per_step` then :func:`summarize`.

    ``occupancy`` feeds every block; when ``occupancy_stp3`` (vehicles or pedestrians, ST-P3's
    variant, see :func:`split_occupancy`) is given, the ``stp3`` block is reduced from a second
    per-step pass on it instead, and ``per_step`` gains ``collision_stp3`` / ``gt_collision_stp3``.
    With ``candidates`` (S, N, 6, 2), an ``oracle`` block holds the same evaluation of
    :func:`oracle_select`'s choice, plus ``num_candidates``."""
    x = check_inputs(pred_xy, gt_xy, gt_mask, occupancy, candidates=candidates, occupancy_stp3=occupancy_stp3)
    result = summarize(per_step(x["pred_xy"], x["gt_xy"], x["gt_mask"], x["occupancy"]))
    if x["occupancy_stp3"] is not None:
        alt = summarize(per_step(x["pred_xy"], x["gt_xy"], x["gt_mask"], x["occupancy_stp3"]))
        result["stp3"] = alt["stp3"]
        result["per_step"]["collision_stp3"] = alt["per_step"]["collision"]
        result["per_step"]["gt_collision_stp3"] = alt["per_step"]["gt_collision"]
    if x["candidates"] is not None:
        chosen = oracle_select(x["candidates"], x["gt_xy"], x["gt_mask"])
        oracle = evaluate(chosen, x["gt_xy"], x["gt_mask"], x["occupancy"], occupancy_stp3=x["occupancy_stp3"])
        oracle["num_candidates"] = int(x["candidates"].shape[1])
        result["oracle"] = oracle
    return result


def flatten_metrics(result: Mapping, prefix: str = "open_loop") -> dict[str, float]:
    """Nested result -> ``{"open_loop/uniad/l2_1s": ..., "open_loop/per_step/l2_t1": ...}``:
    dict levels joined with "/", list items named ``<key>_t<step>`` (step from 1), every value a
    float."""
    flat: dict[str, float] = {}

    def walk(node, path: str) -> None:
        if isinstance(node, Mapping):
            for key in sorted(node):
                walk(node[key], f"{path}/{key}" if path else str(key))
        elif isinstance(node, (list, tuple, np.ndarray)):
            for i, v in enumerate(node):
                walk(v, f"{path}_t{i + 1}")
        elif isinstance(node, (bool, int, float, np.integer, np.floating, np.bool_)):
            flat[path] = float(node)

    walk(result, prefix)
    return flat
