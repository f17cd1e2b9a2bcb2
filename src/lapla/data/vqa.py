"""Templated VQA pairs generated from ground truth (the auxiliary task's data for every source).

Every answer is computed from the frame's own labels, so the pairs are exact, cheap and
deterministic. Sources with human VQA (OmniDrive, DriveLM) add theirs after these.
"""

from __future__ import annotations

import numpy as np

from lapla.data.schema import CATEGORY_PEDESTRIAN, CATEGORY_VEHICLE, COMMANDS

AHEAD_LATERAL = 2.0  # |y| below this counts as "in the ego lane, ahead"
SLOW_DOWN_GAP = 2.0  # seconds of headway below which the car should slow down


def templated_vqa(
    agents_now: np.ndarray, command: int, speed: float, lane_count: int | None = None
) -> list[tuple[str, str]]:
    """Question/answer pairs for one frame.

    agents_now: (K, 8) boxes at step 0 in the ego frame (x forward, y left).
    """
    agents = np.asarray(agents_now, np.float32).reshape(-1, 8)
    pairs: list[tuple[str, str]] = []
    vehicles = agents[agents[:, 7] == CATEGORY_VEHICLE]
    ahead = vehicles[(vehicles[:, 0] > 0) & (np.abs(vehicles[:, 1]) < AHEAD_LATERAL)]
    if len(ahead):
        nearest = ahead[np.argmin(ahead[:, 0])]
        gap = float(nearest[0] - 0.5 * nearest[3])
        pairs.append(("Is there a vehicle ahead in our lane?", "Yes."))
        pairs.append(("How far is the nearest vehicle ahead?", f"About {max(gap, 0.0):.0f} meters."))
    else:
        gap = float("inf")
        pairs.append(("Is there a vehicle ahead in our lane?", "No."))
    headway = gap / max(speed, 0.1)
    if headway < SLOW_DOWN_GAP:
        pairs.append(
            ("Should the ego vehicle slow down?", f"Yes, the vehicle ahead is only {headway:.1f} seconds away.")
        )
    else:
        pairs.append(("Should the ego vehicle slow down?", "No, the lane ahead is clear."))
    pedestrians = agents[agents[:, 7] == CATEGORY_PEDESTRIAN]
    near_peds = int(np.sum(np.hypot(pedestrians[:, 0], pedestrians[:, 1]) < 20.0)) if len(pedestrians) else 0
    pairs.append(("How many pedestrians are within 20 meters?", f"{near_peds}."))
    pairs.append(
        ("How many vehicles are within 30 meters?", f"{int(np.sum(np.hypot(vehicles[:, 0], vehicles[:, 1]) < 30.0))}.")
    )
    if lane_count is not None:
        pairs.append(("How many lanes does the current road have?", f"{lane_count}."))
    pairs.append(
        (
            "What is the navigation command?",
            f"Go {COMMANDS[command]}." if command == 1 else f"Turn {COMMANDS[command]}.",
        )
    )
    pairs.append(("What is the ego vehicle's speed?", f"About {speed:.0f} meters per second."))
    return pairs
