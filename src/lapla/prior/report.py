"""The quantization table (the paper's Table "Action quantization") and the spiral figure."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from lapla.config.quantizers import METHODS  # noqa: E402

LABELS = {"kdisk": "K-Disk", "vq": "VQ", "resvq": "Res-VQ (w/o Hist)", "resvq_hist": "Res-VQ (w/ Hist)"}

# The paper's numbers on nuScenes (ADE m, FDE m, usage %), keyed by method and size index.
PAPER = {
    ("kdisk", 0): (0.2398, 0.4622, 100.00),
    ("kdisk", 1): (0.1705, 0.3242, 99.48),
    ("kdisk", 2): (0.1068, 0.1962, 96.35),
    ("vq", 0): (0.3154, 0.4438, 100.00),
    ("vq", 1): (0.1292, 0.3465, 100.00),
    ("vq", 2): (0.1227, 0.2413, 100.00),
    ("resvq", 0): (0.0184, 0.0299, 100.00),
    ("resvq", 1): (0.0127, 0.0208, 100.00),
    ("resvq", 2): (0.0097, 0.0162, 100.00),
    ("resvq_hist", 0): (0.0084, 0.0108, 100.00),
    ("resvq_hist", 1): (0.0071, 0.0086, 100.00),
    ("resvq_hist", 2): (0.0038, 0.0046, 100.00),
}


def size_label(sizes: list[int]) -> str:
    return str(sizes[0]) if len(sizes) == 1 else "{" + ", ".join(map(str, sizes)) + "}"


def table_rows(results: list[dict]) -> list[dict]:
    rows = []
    for r in sorted(results, key=lambda r: (METHODS.index(r["method"]), r["size_index"])):
        paper = PAPER[(r["method"], r["size_index"])]
        m = r["metrics"]
        rows.append(
            {
                "method": LABELS[r["method"]],
                "key": f"{r['method']}-{r['size_index']}",
                "codebook_size": size_label(r["codebook_sizes"]),
                "ade": m["ade"],
                "fde": m["fde"],
                "usage": m["usage"],
                "paper_ade": paper[0],
                "paper_fde": paper[1],
                "paper_usage": paper[2],
            }
        )
    return rows


def markdown(rows: list[dict], note: str) -> str:
    lines = [
        "# Action quantization",
        "",
        note,
        "",
        "| Method | Codebook size | ADE (m) ↓ | paper, nuScenes | FDE (m) ↓ | paper, nuScenes "
        "| Usage (%) ↑ | paper, nuScenes |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['method']} | {r['codebook_size']} | {r['ade']:.4f} | {r['paper_ade']:.4f} | {r['fde']:.4f} | "
            f"{r['paper_fde']:.4f} | {r['usage']:.2f} | {r['paper_usage']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def table_figure(rows: list[dict], path: str) -> None:
    """The quantization table as an image (what MLflow's run page shows inline): ours beside the
    paper's, best ADE per size in bold."""
    header = ["Method", "Codebook size", "ADE (m)", "paper", "FDE (m)", "paper", "Usage (%)", "paper"]
    cells = [
        [r["method"], r["codebook_size"], f"{r['ade']:.4f}", f"{r['paper_ade']:.4f}", f"{r['fde']:.4f}"]
        + [f"{r['paper_fde']:.4f}", f"{r['usage']:.2f}", f"{r['paper_usage']:.2f}"]
        for r in rows
    ]
    best = {}
    for i, r in enumerate(rows):
        size = r["key"].rsplit("-", 1)[1]
        if size not in best or r["ade"] < rows[best[size]]["ade"]:
            best[size] = i
    fig, ax = plt.subplots(figsize=(11, 0.3 * (len(rows) + 2)))
    ax.axis("off")
    widths = [0.17, 0.17, 0.11, 0.11, 0.11, 0.11, 0.11, 0.11]  # the labels need the room
    table = ax.table(cellText=cells, colLabels=header, colWidths=widths, bbox=[0, 0, 1, 1], cellLoc="center")
    table.auto_set_font_size(False)
    table.set_fontsize(9)
    for (row, col), cell in table.get_celld().items():
        if row == 0:
            cell.set_text_props(weight="bold")
            cell.set_facecolor("#e8e8e8")
        elif col in (3, 5, 7):
            cell.set_text_props(color="#666666")  # the paper's nuScenes numbers
        if row > 0 and col == 2 and row - 1 in best.values():
            cell.set_text_props(weight="bold")
    ax.set_title("Action quantization: held-out ADE / FDE / codebook usage (grey: the paper, nuScenes)", fontsize=10)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def ordering_holds(rows: list[dict]) -> dict[str, dict[str, bool]]:
    """The paper's ordering in ADE, per size: the whole chain Res-VQ+hist < Res-VQ < VQ < K-Disk,
    and its two claims apart: residual beats flat (Res-VQ < VQ < K-Disk), history helps
    (Res-VQ+hist < Res-VQ)."""
    out = {}
    for i in range(3):
        ade = {r["key"].rsplit("-", 1)[0]: r["ade"] for r in rows if r["key"].endswith(f"-{i}")}
        if len(ade) == 4:
            out[f"size_{i}"] = {
                "full_chain": ade["resvq_hist"] < ade["resvq"] < ade["vq"] < ade["kdisk"],
                "residual_beats_flat": ade["resvq"] < ade["vq"] < ade["kdisk"],
                "history_helps": ade["resvq_hist"] < ade["resvq"],
            }
    return out


def spiral_figure(results: list[dict], path: str) -> None:
    """Reconstruction of the kinematic-bicycle spiral by each variant (the paper's figure)."""
    fig, axes = plt.subplots(1, 4, figsize=(16, 4.4), sharex=True, sharey=True)
    for ax, method in zip(axes, METHODS):
        entries = sorted((r for r in results if r["method"] == method), key=lambda r: r["size_index"])
        if not entries:
            continue
        truth = entries[0]["spiral"]["truth"]
        ax.plot(*zip(*truth), "k-", lw=2.5, label="ground truth")
        for r in entries:
            recon = r["spiral"]["reconstruction"]
            ax.plot(
                *zip(*recon), "--", lw=1.4, label=f"{size_label(r['codebook_sizes'])}: ADE {r['metrics']['ade']:.3f} m"
            )
        ax.set_title(LABELS[method])
        ax.set_aspect("equal")
        ax.legend(fontsize=7, loc="best")
        ax.set_xlabel("x (m)")
    axes[0].set_ylabel("y (m)")
    fig.suptitle("Reconstruction of a kinematic-bicycle spiral (ADE: held-out set)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
