"""How close a fused scene comes to the mesh it was rendered from, at each bound.

    python -m benchmarks.fusion              # writes results/fusion.{json,md,png}

For each scene, the simulator orbits the camera around it (structured-light noise),
and the frames are fused (``daemon.fusion.TsdfVolume``, as ``receiver --fuse tsdf``
does) twice over: the raw frames, and each frame after a compact record at every
``--bounds`` (encoded and decoded here, as the encoder and the receiver do; a record is
the same bytes either way).  Against the scene's own mesh:

* accuracy: the fused mesh's vertices' distances to the scene mesh;
* completeness: the distances from the scene's *seen* surface (every frame's ideal,
  noise-free depth, back-projected: the part of the scene any frame could show) to
  the fused mesh;
* F-score at 2 and 5 mm (the harmonic mean of the fractions within each), and the
  Chamfer distance (the mean of the two means).

The bits per frame are the records' mean size.  Poses are the simulator's, exact.
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np

from surfpatch.fusion_report import fusion_figure

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
#: scene, voxel mm, frames, orbit speed deg/s (30 fps), F-score thresholds mm
SCENES = [("face", 1.5, 45, 40.0), ("tabletop", 6.0, 45, 20.0)]
REAL_SCAN = SHARED / "face_james" / "james.obj"


def seen_surface(simulator, frames):
    """The scene points the frames could show: each frame's ideal depth, back-projected
    and posed (mm), subsampled."""
    camera = simulator.camera.codec_camera()
    x, y = camera.rays()
    points = []
    for frame in frames:
        z = frame.ideal_mm
        valid = np.isfinite(z)
        local = np.stack([x[valid] * z[valid], y[valid] * z[valid], z[valid]], axis=-1)
        pose = np.asarray(frame.meta["pose"])
        points.append(local[::37] @ pose[:3, :3].T + pose[:3, 3])
    return np.concatenate(points)


def distances_to_mesh(o3d, vertices, triangles, points):
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(np.asarray(vertices, np.float32))
    mesh.triangle.indices = o3d.core.Tensor(np.asarray(triangles, np.int32))
    scene.add_triangles(mesh)
    return scene.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy()


def scores(o3d, fused, scene_mesh, seen):
    """Accuracy, completeness, F-scores and Chamfer (mm) of a fused mesh."""
    vertices = np.asarray(fused.vertices)
    if not len(vertices):
        return {"vertices": 0}
    accuracy = distances_to_mesh(o3d, scene_mesh.vertices, scene_mesh.triangles, vertices)
    completeness = distances_to_mesh(o3d, vertices, np.asarray(fused.triangles), seen)
    result = {"vertices": len(vertices), "accuracy_mean_mm": float(accuracy.mean()),
              "completeness_mean_mm": float(completeness.mean()),
              "chamfer_mm": float((accuracy.mean() + completeness.mean()) / 2)}
    for tau in (2.0, 5.0):
        precision, recall = float((accuracy <= tau).mean()), float((completeness <= tau).mean())
        result[f"f_score_{tau:g}mm"] = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
        result[f"precision_{tau:g}mm"], result[f"recall_{tau:g}mm"] = precision, recall
    return result


def fuse(frames_depth, camera, poses, voxel_mm):
    from surfpatch.codec import Grid
    from surfpatch.daemon.fusion import TsdfVolume, pinhole_depth
    volume = TsdfVolume(voxel_mm, max_blocks=1 << 17, depth_max_m=8.0)
    started = time.perf_counter()
    for depth, pose in zip(frames_depth, poses):
        volume.integrate(pinhole_depth(Grid.of_frame(depth, 1.0, 1.0, camera=camera)), camera, pose)
    integrate_ms = 1e3 * (time.perf_counter() - started) / len(poses)
    mesh, _ = volume.mesh_and_points()
    return mesh, integrate_ms, volume.blocks


def run_scene(o3d, name, voxel_mm, count, speed, bounds, units=None):
    from surfpatch.codec import CompactCodec, Grid
    from surfpatch.simulators import build_simulator
    simulator = build_simulator(name, camera="pinhole", sensor="structured-light", pose="orbit", speed=speed,
                                units=units)
    frames = [simulator.render(index) for index in range(count)]
    camera = simulator.camera.codec_camera()
    poses = [np.asarray(frame.meta["pose"]) for frame in frames]
    raw = [frame.depth_uint16() for frame in frames]
    scene_mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(simulator.scene.vertices),
                                           o3d.utility.Vector3iVector(simulator.scene.triangles))
    seen = seen_surface(simulator, frames)
    rows = []
    mesh, integrate_ms, blocks = fuse(raw, camera, poses, voxel_mm)
    rows.append({"scene": Path(name).stem, "input": "raw frames", "bound_mm": None, "bits_per_frame": 16 * raw[0].size,
                 "integrate_ms": integrate_ms, "blocks": blocks, **scores(o3d, mesh, scene_mesh, seen)})
    for bound in bounds:
        codec = CompactCodec(max_error_mm=bound)
        decoded, bits = [], []
        for depth in raw:
            record = codec.encode(Grid.of_frame(depth, 1.0, 1.0, camera=camera))
            bits.append(8 * len(record))
            grid = codec.decode(record)
            decoded.append(np.where(grid.valid, grid.z_mm, 0.0))
        mesh, integrate_ms, blocks = fuse(decoded, camera, poses, voxel_mm)
        rows.append({"scene": Path(name).stem, "input": f"compact {bound:g} mm", "bound_mm": bound,
                     "bits_per_frame": float(np.mean(bits)), "integrate_ms": integrate_ms, "blocks": blocks,
                     **scores(o3d, mesh, scene_mesh, seen)})
        print(f"{name} {bound:g} mm: F5 {rows[-1].get('f_score_5mm', 0):.4f} (raw {rows[0].get('f_score_5mm', 0):.4f})",
              flush=True)
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bounds", default="0,1,2,5", help="compact max errors, mm")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "fusion.json")
    args = parser.parse_args()
    import open3d as o3d
    bounds = [float(v) for v in args.bounds.split(",")]
    rows = []
    for name, voxel_mm, count, speed in SCENES:
        rows += run_scene(o3d, name, voxel_mm, count, speed, bounds)
    if REAL_SCAN.is_file():
        rows += run_scene(o3d, str(REAL_SCAN), 1.5, 45, 40.0, bounds)
    args.out.write_text(json.dumps(rows, indent=1) + "\n")
    lines = ["# Fusion of a simulated orbit, raw and through compact records", "",
             "`python -m benchmarks.fusion`: the simulator orbits each scene (structured-light noise, 640 x 480, "
             "exact poses), and the frames are fused into a TSDF (Open3D VoxelBlockGrid, as `receiver --fuse tsdf`) "
             "raw and after a compact record at each bound. Distances in mm to the scene's mesh (accuracy) and "
             "from the scene's seen surface (completeness).", "",
             "| scene | input | KB/frame | accuracy mm | completeness mm | Chamfer mm | F-score 2 mm | F-score 5 mm "
             "| F5 vs raw | integrate ms |", "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for row in rows:
        raw = next(r for r in rows if r["scene"] == row["scene"] and r["bound_mm"] is None)
        ratio = row["f_score_5mm"] / raw["f_score_5mm"] - 1 if raw.get("f_score_5mm") else float("nan")
        lines.append(f"| {row['scene']} | {row['input']} | {row['bits_per_frame'] / 8e3:.1f} | "
                     f"{row['accuracy_mean_mm']:.2f} | {row['completeness_mean_mm']:.2f} | {row['chamfer_mm']:.2f} | "
                     f"{row['f_score_2mm']:.4f} | {row['f_score_5mm']:.4f} | {ratio:+.2%} | "
                     f"{row['integrate_ms']:.0f} |")
    fusion_figure(rows, args.out.with_suffix(".png"))       # the figure surfpatch report --fusion draws
    lines += ["", f"![fused error against bits per frame]({args.out.with_suffix('.png').name})"]
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
