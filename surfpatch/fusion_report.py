"""The fused-scene figures of ``surfpatch report --fusion FILE``: reconstruction error
against bits per frame.

``FILE`` is what ``python -m benchmarks.fusion`` writes (``results/fusion.json``): one
row per scene and input (the raw frames, then compact records at each bound) with the
fused surface's accuracy, completeness, Chamfer distance and F-scores at 2 and 5 mm
against the scene's mesh, and the records' mean bits per frame.  The report draws
``fusion.png`` (one panel per scene: Chamfer distance and F-scores against KB per frame,
the raw frames' as dashed lines) and a table of the same rows.
"""

import json
import math
from collections.abc import Sequence
from os import PathLike
from pathlib import Path
from typing import Any

from surfpatch.codec import SurfpatchError

__all__ = ["read_fusion", "fusion_figure", "fusion_table"]

#: What every row has; a file without them is not a fusion result.
ROW_KEYS = ("scene", "input", "bound_mm", "bits_per_frame", "chamfer_mm", "f_score_2mm", "f_score_5mm",
            "accuracy_mean_mm", "completeness_mean_mm")
MAX_BYTES = 16 << 20


def read_fusion(path: "str | PathLike[str]") -> "list[dict[str, Any]]":
    """The rows of a fusion result file, checked: one line naming the file and what is
    wrong with it otherwise."""
    path = Path(path)
    rows = _load(path)
    if not isinstance(rows, list) or not rows:
        raise SurfpatchError(f"--fusion {path}: not a list of rows (python -m benchmarks.fusion writes one)")
    for number, row in enumerate(rows):
        _check_row(path, number, row)
    for scene in {row["scene"] for row in rows}:
        if sum(1 for row in rows if row["scene"] == scene and row["bound_mm"] is None) != 1:
            raise SurfpatchError(f"--fusion {path}: scene {scene!r} needs exactly one raw-frames row (bound_mm null)")
    return rows


def _load(path: Path) -> Any:
    try:
        size = path.stat().st_size
        if size > MAX_BYTES:
            raise SurfpatchError(f"--fusion {path}: {size} bytes is not a fusion result (at most {MAX_BYTES})")
        return json.loads(path.read_text())
    except OSError as exc:
        raise SurfpatchError(f"--fusion {path}: {exc.strerror or exc}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SurfpatchError(f"--fusion {path}: not JSON ({exc})") from None


def _check_row(path: Path, number: int, row: Any) -> None:
    missing = [key for key in ROW_KEYS if not isinstance(row, dict) or key not in row]
    if missing:
        raise SurfpatchError(f"--fusion {path}: row {number} has no {', '.join(missing)}")
    if not (isinstance(row["scene"], str) and isinstance(row["input"], str)):
        raise SurfpatchError(f"--fusion {path}: row {number}'s scene and input are not names")
    numbers = [row[key] for key in ROW_KEYS[3:]] + ([] if row["bound_mm"] is None else [row["bound_mm"]])
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in numbers):
        raise SurfpatchError(f"--fusion {path}: row {number} has a figure that is not a finite number")


def fusion_figure(rows: "Sequence[dict[str, Any]]", path: "str | PathLike[str]") -> Path:
    """``path`` (a PNG): per scene, the fused surface's Chamfer distance (left axis) and
    F-scores (right axis) against record KB per frame, the raw frames' as dashed lines."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    scenes = sorted({row["scene"] for row in rows})
    fig, axes = plt.subplots(1, len(scenes), figsize=(5.2 * len(scenes), 4.2), squeeze=False)
    for axis, scene in zip(axes[0], scenes):
        coded = sorted((r for r in rows if r["scene"] == scene and r["bound_mm"] is not None),
                       key=lambda r: r["bits_per_frame"])
        raw = next(r for r in rows if r["scene"] == scene and r["bound_mm"] is None)
        kb = [r["bits_per_frame"] / 8e3 for r in coded]
        axis.plot(kb, [r["chamfer_mm"] for r in coded], "o-", color="C0", label="Chamfer (compact)")
        axis.axhline(raw["chamfer_mm"], color="C0", linestyle="--", linewidth=1,
                     label=f"Chamfer, raw frames ({raw['bits_per_frame'] / 8e3:.0f} KB)")
        for r, x in zip(coded, kb):
            axis.annotate(f"{r['bound_mm']:g} mm", (x, r["chamfer_mm"]), fontsize=8, textcoords="offset points",
                          xytext=(3, 3))
        axis.set_xlabel("record KB per frame")
        axis.set_ylabel("Chamfer distance to the scene (mm)")
        right = axis.twinx()
        for key, colour, name in (("f_score_5mm", "C2", "F-score 5 mm"), ("f_score_2mm", "C3", "F-score 2 mm")):
            right.plot(kb, [r[key] for r in coded], "s:", color=colour, label=name)
            right.axhline(raw[key], color=colour, linestyle="--", linewidth=1)
        right.set_ylim(0, 1.02)
        right.set_ylabel("F-score")
        axis.set_title(scene)
        handles = axis.get_legend_handles_labels()
        more = right.get_legend_handles_labels()
        axis.legend(handles[0] + more[0], handles[1] + more[1], fontsize=7, loc="center right")
    fig.suptitle("TSDF fusion of a simulated orbit: reconstruction error against bits per frame", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def fusion_table(rows: "Sequence[dict[str, Any]]") -> "list[list[str]]":
    """The rows as table cells: scene, input, KB/frame, Chamfer, F2, F5, F5 against raw."""
    table = []
    for row in rows:
        raw = next(r for r in rows if r["scene"] == row["scene"] and r["bound_mm"] is None)
        change = row["f_score_5mm"] / raw["f_score_5mm"] - 1 if raw["f_score_5mm"] else math.nan
        table.append([str(row["scene"]), str(row["input"]), f"{row['bits_per_frame'] / 8e3:.1f}",
                      f"{row['chamfer_mm']:.2f}", f"{row['f_score_2mm']:.4f}", f"{row['f_score_5mm']:.4f}",
                      f"{change:+.2%}"])
    return table
