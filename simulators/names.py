"""The simulator's names and choices, in a module that imports nothing (the command
line's options are built from them; the modules that implement each import them)."""

__all__ = ["SCENE_NAMES", "CAMERA_NAMES", "POSE_SPEEDS", "SENSOR_NAMES", "FRAME_FORMATS"]

#: Built-in scenes (a mesh file is a scene too).
SCENE_NAMES = ("face", "tabletop", "terrain")
CAMERA_NAMES = ("pinhole", "ortho")
#: Camera/object motions and their default speed: deg/s for orbit and rotate, mm/s for scan.
POSE_SPEEDS = {"fixed": 0.0, "orbit": 10.0, "scan": 50.0, "rotate": 5.0}
SENSOR_NAMES = ("ideal", "tof", "structured-light")
#: What `surfpatch simulate --out` writes: uint16 mm PNG, or float mm .npz.
FRAME_FORMATS = ("png", "npz")
