"""Simulated frames beside real ones: the statistics of `surfpatch simulate --describe`.

    python -m benchmarks.simulator_vs_real [--data DIR] [--out results/simulator]

Renders the tabletop scene with the Kinect-like structured-light model and the
time-of-flight model (640 x 480 pinhole, fx = fy = 525), sets their statistics beside
the real Kinect frames and an Azure Kinect frame, times rendering per frame for every
scene, camera and sensor, and writes ``<out>.json``, ``<out>.md`` and ``<out>.png``
(the frames side by side).
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from surfpatch.codec import load_grid
from surfpatch.simulators import build_simulator, frame_stats

REAL = [("Kinect (PCL frame_..._depth.tiff)", "kinect_pcl/frame_20121214T142255.814212_depth.tiff"),
        ("Kinect (PCL capture0001)", "kinect_pcl/capture0001_depth_mm.png"),
        ("Azure Kinect (Room0)", "azure_kinect_zdepth/TestVector0_Room0.png")]
TIMED_FRAMES = 20


def timing(scene, camera, sensor):
    sim = build_simulator(scene, camera, sensor, pitch_mm=0.5, pose="orbit")
    sim.render(0)                                      # warm-up: BVH build, first allocation
    started = time.perf_counter()
    for index in range(1, TIMED_FRAMES + 1):
        sim.render(index)
    return 1e3 * (time.perf_counter() - started) / TIMED_FRAMES


def main(argv=None):
    root = Path(__file__).resolve().parent.parent
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=root.parent / "shared" / "data")
    parser.add_argument("--out", type=Path, default=root / "results" / "simulator")
    args = parser.parse_args(argv)

    rows, images = [], []
    for sensor in ("structured-light", "tof"):
        sim = build_simulator("tabletop", "pinhole", sensor, seed=0)
        sim.render(0)
        frame = sim.render(1)
        stats = frame_stats(frame.depth_uint16())
        rows.append({"frame": f"simulated tabletop, {sensor}", **stats, "render_ms": round(frame.render_ms, 1)})
        images.append((rows[-1]["frame"], frame.depth_mm))
    for label, relative in REAL:
        path = args.data / relative
        if path.is_file():
            z = load_grid(path).z_mm
            rows.append({"frame": label, **frame_stats(z), "render_ms": None})
            images.append((label, z))
        else:
            print(f"skip {label}: {path} not found", file=sys.stderr)

    timings = []
    for scene in ("face", "tabletop", "terrain"):
        for camera in ("pinhole", "ortho"):
            for sensor in ("ideal", "tof", "structured-light"):
                timings.append({"scene": scene, "camera": camera, "sensor": sensor,
                                "render_ms": round(timing(scene, camera, sensor), 1)})
                print(f"timed {scene} {camera} {sensor}: {timings[-1]['render_ms']} ms", file=sys.stderr)

    args.out.parent.mkdir(parents=True, exist_ok=True)
    Path(f"{args.out}.json").write_text(json.dumps({"frames": rows, "render_timing": timings}, indent=1) + "\n")
    lines = ["| frame | invalid | distinct values | flat-patch sigma mm | depth range mm | render ms |",
             "|---|---:|---:|---:|---|---:|"]
    for r in rows:
        lines.append(f"| {r['frame']} | {100 * r['fraction_invalid']:.1f} % | {r['distinct_values']} | "
                     f"{r['flat_patch_sigma_mm']:.2f} | {r['depth_min_mm']:.0f}-{r['depth_max_mm']:.0f} | "
                     f"{r['render_ms'] if r['render_ms'] is not None else '-'} |")
    lines += ["", f"Render time per 640 x 480 frame (mean of {TIMED_FRAMES}, orbit pose, after one warm-up):", "",
              "| scene | camera | ideal ms | tof ms | structured-light ms |", "|---|---|---:|---:|---:|"]
    for scene in ("face", "tabletop", "terrain"):
        for camera in ("pinhole", "ortho"):
            t = {r["sensor"]: r["render_ms"] for r in timings if r["scene"] == scene and r["camera"] == camera}
            lines.append(f"| {scene} | {camera} | {t['ideal']} | {t['tof']} | {t['structured-light']} |")
    Path(f"{args.out}.md").write_text("\n".join(lines) + "\n")
    _plot(images, Path(f"{args.out}.png"))
    print(f"wrote {args.out}.json, .md and .png", file=sys.stderr)


def _plot(images, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(images), figsize=(4.2 * len(images), 3.6))
    for ax, (label, z) in zip(np.atleast_1d(axes), images):
        shown = ax.imshow(np.ma.masked_invalid(z), cmap="viridis")
        ax.set_title(label, fontsize=9)
        ax.set_axis_off()
        fig.colorbar(shown, ax=ax, fraction=0.04, label="depth (mm); white = invalid")
    fig.tight_layout()
    fig.savefig(path, dpi=80)


if __name__ == "__main__":
    main()
