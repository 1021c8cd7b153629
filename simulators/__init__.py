"""surfpatch.simulators: a synthetic depth scanner built on open3d ray casting.

    >>> from surfpatch.simulators import build_simulator
    >>> sim = build_simulator("tabletop", "pinhole", "structured-light", seed=1)
    >>> frame = sim.render(0)          # frame.depth_mm: float mm, NaN = invalid

Scenes (:mod:`.scenes`), cameras and poses (:mod:`.cameras`), sensor models
(:mod:`.sensors`), rendering (:mod:`.render`), statistics (:mod:`.stats`) and output to
files or a live ZeroMQ stream (:mod:`.output`).  open3d is imported when a simulator is
built, not when this package is imported.
"""

from surfpatch.base import lazy_exports

#: public name -> the module that defines it (loaded on first use, PEP 562, so that
#: :mod:`.names` costs nothing: the command line builds its options from it)
_EXPORTS = {"OrthoCamera": ".cameras", "PinholeCamera": ".cameras", "POSES": ".cameras", "SENSORS": ".sensors",
            "frame_stats": ".stats", "frame_pitch_mm": ".output", "simulated_wire": ".output",
            "write_frame": ".output", "publish_frames": ".output"}

__all__ = ["build_simulator", *_EXPORTS]
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)


def build_simulator(scene="tabletop", camera="pinhole", sensor="structured-light", *, size=(640, 480),
                    intrinsics=None, pitch_mm=0.5, pose="fixed", speed=None, fps=30.0, seed=0, units=None):
    """A :class:`.render.Simulator` from names and numbers (what `surfpatch simulate` takes)."""
    from surfpatch.base import InputError

    from .cameras import POSES, OrthoCamera, PinholeCamera
    from .render import Simulator
    from .scenes import make_scene
    from .sensors import SENSORS

    width, height = size
    if width < 1 or height < 1:
        raise InputError(f"frame size must be positive, got {width}x{height}")
    if not fps > 0:
        raise InputError(f"fps must be > 0, got {fps}")
    if camera == "pinhole":
        fx, fy, cx, cy = intrinsics or (525.0, 525.0, (width - 1) / 2, (height - 1) / 2)
        cam = PinholeCamera(width, height, fx, fy, cx, cy)
    elif camera == "ortho":
        cam = OrthoCamera(width, height, pitch_mm)
    else:
        raise InputError(f"unknown camera {camera!r}: choose ortho or pinhole")
    if sensor not in SENSORS:
        raise InputError(f"unknown sensor {sensor!r}: choose one of {', '.join(SENSORS)}")
    if pose not in POSES:
        raise InputError(f"unknown pose {pose!r}: choose one of {', '.join(POSES)}")
    return Simulator(make_scene(scene, units), cam, SENSORS[sensor](), pose=pose, speed=speed, fps=fps, seed=seed)
