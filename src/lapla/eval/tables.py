"""The open-loop table in the paper's layout, with the paper's published rows kept apart."""

from __future__ import annotations

NA = None
# Paper, Table "Open-loop planning performance on the nuScenes benchmark" and the ablation table:
# ST-P3 L2 (1s, 2s, 3s, avg), ST-P3 collision %, UniAD L2, UniAD collision %.
PAPER_ROWS = {
    "UniAD": ((0.44, 0.67, 0.96, 0.69), (0.04, 0.08, 0.23, 0.12), (0.48, 0.96, 1.65, 1.03), (0.05, 0.17, 0.71, 0.31)),
    "AutoVLA (action only)": (
        (0.22, 0.39, 0.61, 0.41),
        (0.10, 0.17, 0.28, 0.18),
        (0.29, 0.67, 1.17, 0.71),
        (0.15, 0.34, 0.56, 0.35),
    ),
    "M1 (MLP head)": (
        (0.51, 0.97, 1.54, 1.00),
        (0.35, 0.50, 1.15, 0.66),
        (0.70, 1.70, 3.03, 1.81),
        (0.38, 1.04, 3.03, 1.48),
    ),
    "M2 (trained decoder)": (
        (0.44, 0.67, 0.95, 0.69),
        (0.13, 0.41, 0.87, 0.47),
        (0.57, 1.11, 1.71, 1.13),
        (0.20, 0.91, 2.02, 1.04),
    ),
    "M3' (LaPla w/o VQA)": (
        (0.30, 0.40, 0.54, 0.41),
        (0.27, 0.26, 0.43, 0.32),
        (0.36, 0.53, 0.99, 0.63),
        (0.27, 0.33, 0.92, 0.50),
    ),
    "M3 (LaPla)": (
        (0.29, 0.37, 0.52, 0.39),
        (0.21, 0.27, 0.43, 0.30),
        (0.35, 0.49, 0.98, 0.60),
        (0.27, 0.39, 0.90, 0.52),
    ),
}
KEYS = ("1s", "2s", "3s", "avg")


def row_values(result: dict) -> tuple:
    """One open_loop.evaluate() result -> the paper's 16 numbers."""
    return tuple(
        tuple(result[conv][f"{metric}_{k}"] for k in KEYS)
        for conv, metric in (("stp3", "l2"), ("stp3", "collision"), ("uniad", "l2"), ("uniad", "collision"))
    )


def markdown(rows: list[tuple[str, dict]], dataset: str) -> str:
    """rows: (label, evaluate() result) measured here; the paper's rows follow, labelled."""
    head = (
        "| Model | source | ST-P3 L2 1s | 2s | 3s | Avg. | ST-P3 Coll. % 1s | 2s | 3s | Avg. "
        "| UniAD L2 1s | 2s | 3s | Avg. | UniAD Coll. % 1s | 2s | 3s | Avg. |"
    )
    lines = [head, "|" + "---|" * 18]

    def fmt(values):
        return " | ".join(f"{v:.2f}" for group in values for v in group)

    for label, result in rows:
        lines.append(f"| {label} | ours, {dataset} (n={result['num_samples']}) | {fmt(row_values(result))} |")
    for label, values in PAPER_ROWS.items():
        lines.append(f"| {label} | paper, nuScenes | {fmt(values)} |")
    return "\n".join(lines) + "\n"
