"""File front end of the open-loop metrics: ``lapla eval metrics --input FILE.npz --output FILE.json``.

The ``.npz`` holds, in the canonical frame (x forward, y left, metres) and the project's grid
layout (the UniAD layout, :mod:`lapla.data.bev`: the row grows forward, the column rightward):

==================  =====================  ======================================================
array               shape, dtype           meaning
==================  =====================  ======================================================
``pred_xy``         (S, 6, 2) float        predicted waypoints, t = 1..6 at 2 Hz
``gt_xy``           (S, 6, 2) float        ground-truth waypoints (any finite value where masked)
``gt_mask``         (S, 6) bool or 0/1     whether the GT waypoint exists
``occupancy``       (S, 6, 200, 200)       vehicles, uint8 (or bool): 0 free, > 0 occupied; a
                    uint8                  missing future frame is 255 in every cell (fully
                                           occupied); a frame may hold 255 only if all of it does
``occupancy_stp3``  as ``occupancy``       optional: vehicles or pedestrians, ST-P3's variant
``candidates``      (S, N, 6, 2) float     optional: N candidate trajectories (best-of-N oracle)
==================  =====================  ======================================================

The output is :func:`lapla.eval.open_loop.evaluate`'s nested result as JSON (flatten it with
:func:`lapla.eval.open_loop.flatten_metrics` to log it), written atomically. Bad input (a missing
or unknown array, a wrong shape or dtype, a NaN, a grid of the wrong size, 255 mixed into a frame)
prints one message naming the array and its shape to stderr, returns 2 and writes nothing.
"""

from __future__ import annotations

import argparse
import json
import sys
import zipfile

import numpy as np

from lapla.eval import open_loop
from lapla.io import atomic_file

REQUIRED = ("pred_xy", "gt_xy", "gt_mask", "occupancy")
OPTIONAL = ("occupancy_stp3", "candidates")
MISSING_FRAME = 255


def _check_occupancy(name: str, occ: np.ndarray) -> None:
    if occ.dtype not in (np.uint8, np.bool_):
        raise ValueError(f"{name}: expected dtype uint8 (or bool), got {occ.dtype} with shape {occ.shape}")
    if occ.dtype == np.uint8:
        marked = (occ == MISSING_FRAME).any(axis=(-2, -1))
        whole = (occ == MISSING_FRAME).all(axis=(-2, -1))
        bad = np.argwhere(marked & ~whole)
        if bad.size:
            s, t = (int(i) for i in bad[0])
            raise ValueError(
                f"{name}: frame [{s}, {t}] of shape {occ.shape} mixes the missing-frame value "
                f"{MISSING_FRAME} with other values (a missing frame must be {MISSING_FRAME} everywhere)"
            )


def load_arrays(input_npz: str) -> dict:
    """Read and validate the input file; ValueError on any problem."""
    try:
        with np.load(input_npz, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
    except FileNotFoundError:
        raise ValueError(f"input file not found: {input_npz}") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise ValueError(f"cannot read {input_npz} as .npz: {e}") from None
    missing = [k for k in REQUIRED if k not in arrays]
    if missing:
        raise ValueError(f"{input_npz}: missing array(s) {missing}; found {sorted(arrays)}")
    unknown = sorted(set(arrays) - set(REQUIRED) - set(OPTIONAL))
    if unknown:
        raise ValueError(
            f"{input_npz}: unknown array(s) {unknown}; expected {list(REQUIRED)} and optionally {list(OPTIONAL)}"
        )
    checked = open_loop.check_inputs(
        arrays["pred_xy"],
        arrays["gt_xy"],
        arrays["gt_mask"],
        arrays["occupancy"],
        candidates=arrays.get("candidates"),
        occupancy_stp3=arrays.get("occupancy_stp3"),
    )
    for name in ("occupancy", "occupancy_stp3"):
        if checked[name] is not None:
            _check_occupancy(name, checked[name])
    return checked


def run(input_npz: str, output_json: str) -> int:
    """Evaluate ``input_npz`` and write the metrics to ``output_json``. 0 on success; 2 (message on
    stderr, nothing written) on bad input."""
    try:
        x = load_arrays(input_npz)
        result = open_loop.evaluate(
            x["pred_xy"],
            x["gt_xy"],
            x["gt_mask"],
            x["occupancy"],
            candidates=x["candidates"],
            occupancy_stp3=x["occupancy_stp3"],
        )
    except ValueError as e:
        print(f"lapla eval metrics: error: {e}", file=sys.stderr)
        return 2
    text = json.dumps(result, indent=2, sort_keys=True) + "\n"
    with atomic_file(output_json) as f:
        f.write(text)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="lapla eval metrics", description="Open-loop planning metrics (L2, collision) of an .npz of trajectories."
    )
    parser.add_argument(
        "--input", required=True, help="input .npz (pred_xy, gt_xy, gt_mask, occupancy[, occupancy_stp3, candidates])"
    )
    parser.add_argument("--output", required=True, help="output .json")
    args = parser.parse_args(argv)
    return run(args.input, args.output)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
