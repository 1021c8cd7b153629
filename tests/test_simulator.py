"""The simulated scanner: analytic depth, seeded noise, sensor effects, files, live stream."""

import json
import threading

import numpy as np
import pytest

pytest.importorskip("open3d")

from surfpatch.codec import load_grid
from surfpatch.daemon.replay import open_publisher
from surfpatch.simulators import build_simulator, frame_stats, publish_frames, write_frame
from surfpatch.simulators.cameras import OrthoCamera, PinholeCamera
from surfpatch.simulators.render import Simulator
from surfpatch.simulators.scenes import Scene, make_scene
from surfpatch.simulators.sensors import IdealSensor, StructuredLightSensor, ToFSensor


def plane_scene(depth_mm, slope_x=0.0, half_size=20000.0):
    """The plane z = depth + slope_x * x as two triangles."""
    corners = np.array([[-half_size, -half_size], [half_size, -half_size], [half_size, half_size],
                        [-half_size, half_size]])
    vertices = np.column_stack([corners, depth_mm + slope_x * corners[:, 0]])
    return Scene("plane", vertices, np.array([[0, 1, 2], [0, 2, 3]]), np.array([0.0, 0.0, depth_mm]))


def test_pinhole_plane_depth_is_analytic():
    camera = PinholeCamera(64, 48, 50.0, 50.0, 31.5, 23.5)
    sim = Simulator(plane_scene(1000.0, slope_x=0.2), camera, IdealSensor())
    depth = sim.render(0).depth_mm
    c = np.arange(64)
    a = (c - camera.cx) / camera.fx                  # ray x per unit z
    expected = np.broadcast_to(1000.0 / (1 - 0.2 * a), depth.shape)   # t = 1000 + 0.2 * t * a
    np.testing.assert_allclose(depth, expected, atol=1e-3, rtol=0)


def test_ortho_grid_is_regular_in_mm():
    camera = OrthoCamera(40, 30, 0.5)
    sim = Simulator(plane_scene(700.0, slope_x=0.1), camera, IdealSensor())
    depth = sim.render(0).depth_mm
    x = (np.arange(40) - 19.5) * 0.5
    np.testing.assert_allclose(depth, np.broadcast_to(700.0 + 0.1 * x, depth.shape), atol=1e-3, rtol=0)


class VertexCamera:
    """Orthographic rays through given (x, y) points: a test camera."""
    kind = "ortho"

    def __init__(self, xy):
        self.xy = xy

    def rays(self):
        origins = np.zeros((1, len(self.xy), 3))
        origins[0, :, :2] = self.xy
        directions = np.zeros_like(origins)
        directions[..., 2] = 1.0
        return origins, directions

    def describe(self):
        return {"type": "test"}


def test_sphere_depth_is_analytic_at_its_vertices():
    """A tessellated sphere is exact at its vertices: rays through the front vertices
    hit at the analytic depth z = c - sqrt(r^2 - x^2 - y^2)."""
    import open3d as o3d
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=150.0, resolution=40)
    mesh.translate((0.0, 0.0, 900.0))
    vertices = np.asarray(mesh.vertices)
    front = vertices[(vertices[:, 2] < 900.0 - 30.0)]
    scene = Scene("sphere", vertices, np.asarray(mesh.triangles), np.array([0.0, 0.0, 900.0]))
    sim = Simulator(scene, VertexCamera(front[:, :2]), IdealSensor())
    depth = sim.render(0).depth_mm[0]
    analytic = 900.0 - np.sqrt(150.0 ** 2 - front[:, 0] ** 2 - front[:, 1] ** 2)
    np.testing.assert_allclose(depth, analytic, atol=1e-3, rtol=0)


@pytest.mark.parametrize("sensor", ["tof", "structured-light"])
def test_same_seed_same_frames(sensor):
    a = build_simulator("tabletop", "pinhole", sensor, size=(80, 60), intrinsics=(66, 66, 39.5, 29.5), seed=3)
    b = build_simulator("tabletop", "pinhole", sensor, size=(80, 60), intrinsics=(66, 66, 39.5, 29.5), seed=3)
    c = build_simulator("tabletop", "pinhole", sensor, size=(80, 60), intrinsics=(66, 66, 39.5, 29.5), seed=4)
    np.testing.assert_array_equal(a.render(2).depth_mm, b.render(2).depth_mm)
    np.testing.assert_array_equal(a.render(1).depth_mm, b.render(1).depth_mm)     # order does not matter
    assert not np.array_equal(a.render(2).depth_mm, c.render(2).depth_mm, equal_nan=True)


@pytest.mark.parametrize("depth_mm", [800.0, 2500.0])
def test_tof_sigma_matches_its_parameter(depth_mm):
    sensor = ToFSensor(sigma_1m_mm=3.0)
    sim = Simulator(plane_scene(depth_mm), PinholeCamera(320, 240, 262.5, 262.5, 159.5, 119.5), sensor, seed=1)
    frame = sim.render(0)
    noise = frame.depth_mm - frame.ideal_mm
    assert np.isnan(noise).sum() == 0
    # sigma grows with the distance along each ray; the plane is fronto-parallel, so z = depth.
    assert np.std(noise) == pytest.approx(3.0 * depth_mm / 1000.0, rel=0.02)


def test_tof_invalid_out_of_range_and_at_grazing_incidence():
    camera = PinholeCamera(64, 48, 50.0, 50.0, 31.5, 23.5)
    far = Simulator(plane_scene(4500.0), camera, ToFSensor(far_mm=4000.0)).render(0)
    assert np.isnan(far.depth_mm).all()
    # Parallel rays on a plane 87 degrees from facing them: cos = 0.050 < 0.08 everywhere.
    grazing = Simulator(plane_scene(1000.0, slope_x=20.0), OrthoCamera(64, 48, 1.0), ToFSensor()).render(0)
    assert np.isnan(grazing.depth_mm).all()
    # At 45 degrees (cos = 0.71) nothing drops out.
    tilted = Simulator(plane_scene(1000.0, slope_x=1.0), OrthoCamera(64, 48, 1.0), ToFSensor()).render(0)
    assert not np.isnan(tilted.depth_mm).any()


def test_tof_flying_pixels_only_at_depth_edges():
    scene = make_scene("tabletop")
    sim = Simulator(scene, PinholeCamera(160, 120, 131.25, 131.25, 79.5, 59.5), ToFSensor(sigma_1m_mm=0.0,
                                                                                            grazing_cos=0.0,
                                                                                            grazing_soft_cos=1e-9))
    frame = sim.render(0)
    from surfpatch.simulators.sensors import depth_edges
    moved = ~np.isclose(frame.depth_mm, frame.ideal_mm, atol=1e-6) & ~np.isnan(frame.depth_mm)
    assert moved.any() and not (moved & ~depth_edges(frame.ideal_mm, 30.0)).any()


def test_structured_light_quantises_and_shadows():
    sensor = StructuredLightSensor(disparity_sigma_px=0.0, edge_hole_probability=0.0)
    camera = PinholeCamera(160, 120, 131.25, 131.25, 79.5, 59.5)
    frame = Simulator(plane_scene(1500.0, slope_x=0.3), camera, sensor).render(0)
    values = frame.depth_mm[~np.isnan(frame.depth_mm)]
    fb = sensor.focal_px * sensor.baseline_mm
    disparity_steps = fb / values * sensor.subpixel
    np.testing.assert_allclose(disparity_steps, np.round(disparity_steps), atol=1e-6)
    assert np.unique(values).size < 0.1 * values.size
    # A box in front of a wall: the projector, to the right, leaves a shadow on the wall
    # at the box's left edge; those pixels are invalid.
    import open3d as o3d
    wall = plane_scene(2000.0)
    box = o3d.geometry.TriangleMesh.create_box(200, 200, 200)
    box.translate((-100, -100, 1000))
    vertices = np.vstack([wall.vertices, np.asarray(box.vertices)])
    tris = np.vstack([wall.triangles, np.asarray(box.triangles) + len(wall.vertices)])
    sim = Simulator(Scene("box", vertices, tris, np.zeros(3)), camera, sensor)
    render = sim.render_ideal(np.eye(4))
    frame = sim.render(0)
    assert render.shadow.sum() > 20
    assert np.isnan(frame.depth_mm[render.shadow]).all()
    box_columns = np.nonzero((render.depth_mm < 1500).any(axis=0))[0]
    shadow_columns = np.nonzero(render.shadow.any(axis=0))[0]
    assert shadow_columns.max() < box_columns.max() and shadow_columns.min() < box_columns.min()


@pytest.mark.parametrize("fmt", ["png", "npz"])
def test_file_output_round_trips_through_the_codec_loaders(tmp_path, fmt):
    sim = build_simulator("face", "ortho", "tof", size=(120, 160), pitch_mm=1.25, seed=2)
    frame = sim.render(0)
    path = write_frame(frame, sim.camera, tmp_path, fmt)
    grid = load_grid(path)
    assert (grid.k1_mm, grid.k2_mm) == (1.25, 1.25)
    if fmt == "png":
        np.testing.assert_array_equal(np.nan_to_num(grid.z_mm).astype(np.uint16), frame.depth_uint16())
    else:
        np.testing.assert_array_equal(grid.z_mm, frame.depth_mm)
    sidecar = json.loads((tmp_path / f"{path.name}.json").read_text())
    assert sidecar["sensor"]["model"] == "tof" and sidecar["seed"] == 2 and sidecar["camera"]["type"] == "ortho"
    assert len(sidecar["pose"]) == 4 and "capture_ns" in sidecar


def test_stats_of_a_structured_light_frame():
    sim = build_simulator("tabletop", "pinhole", "structured-light", size=(160, 120),
                          intrinsics=(131.25, 131.25, 79.5, 59.5))
    stats = frame_stats(sim.render(0).depth_uint16())
    assert 0 < stats["fraction_invalid"] < 0.5 and stats["distinct_values"] < 400
    assert 0 < stats["flat_patch_sigma_mm"] < 20


def test_publishing_delivers_every_frame_in_order():
    import zmq

    from surfpatch.daemon.wire import frame_array, unpack
    sim = build_simulator("terrain", "pinhole", "ideal", size=(64, 48), intrinsics=(52.5, 52.5, 31.5, 23.5),
                          fps=200.0)
    context = zmq.Context()
    socket = open_publisher(context, "tcp://127.0.0.1:*")
    endpoint = socket.last_endpoint.decode()
    subscriber = context.socket(zmq.SUB)
    subscriber.setsockopt(zmq.LINGER, 0)
    subscriber.setsockopt(zmq.SUBSCRIBE, b"frame.")
    result = {}
    publisher = threading.Thread(target=lambda: result.update(
        publish_frames(sim, 25, socket, "terrain-cam", wait_s=10, progress=False)))
    publisher.start()
    subscriber.connect(endpoint)
    received = []
    try:
        while len(received) < 25 and subscriber.poll(10_000):
            received.append(unpack(subscriber.recv_multipart()))
    finally:
        publisher.join(timeout=30)
        subscriber.close()
        context.destroy(linger=0)
    assert [m.seq for m in received] == list(range(25))
    assert all(m.sensor == "terrain-cam" for m in received)
    assert all(b.capture_ns >= a.capture_ns for a, b in zip(received, received[1:]))
    np.testing.assert_array_equal(frame_array(received[3]), sim.render(3).depth_uint16())
    assert result["frames_sent"] == 25 and "frames_late" in result


@pytest.mark.parametrize("depth_mm, valid", [(2000.0, True), (2500.0, False)])
def test_weak_returns_are_lost(depth_mm, valid):
    """Signal = albedo cos / (z / 1 m)^2 against min_signal 0.06: a 0.3-albedo plane
    facing the sensor gives 0.075 at 2 m (kept) and 0.048 at 2.5 m (lost)."""
    scene = plane_scene(depth_mm)
    scene.albedo[:] = 0.3
    sensor = StructuredLightSensor(disparity_sigma_px=0.0, edge_hole_probability=0.0)
    frame = Simulator(scene, OrthoCamera(32, 24, 1.0), sensor).render(0)
    assert (~np.isnan(frame.depth_mm)).all() if valid else np.isnan(frame.depth_mm).all()
