"""Where a depth frame's camera comes from on the command line: ``--intrinsics``.

``--intrinsics`` takes ``FX,FY,CX,CY`` (pixels) or a file:

* Open3D's ``PinholeCameraIntrinsic`` JSON (``o3d.io.write_pinhole_camera_intrinsic``):
  ``width``, ``height`` and ``intrinsic_matrix``, the 3 x 3 matrix column by column;
* a ROS ``camera_info`` YAML, the format ``camera_calibration`` writes and
  ``camera_info_manager`` reads: ``image_width``, ``image_height``, ``camera_matrix``
  (row by row), ``distortion_model`` and ``distortion_coefficients`` (``plumb_bob``:
  k1 k2 p1 p2 k3; ``rational_polynomial``: k1 k2 p1 p2 k3 k4 k5 k6; ``equidistant``:
  k1 k2 k3 k4).

Each gives the camera's config without the depth scale (``--depth-scale``) and,
for ``FX,FY,CX,CY``, without the image size, which the frame then supplies.
Anything malformed is a one-line :class:`~surfpatch.base.SurfpatchError` naming
the file.
"""

import json
import math
from pathlib import Path

from surfpatch.base import SurfpatchError

__all__ = ["read_intrinsics"]

def read_intrinsics(text):
    """The camera config (a dict for ``Camera.from_config``, maybe without width and
    height) of an ``--intrinsics`` value."""
    path = Path(text)
    if path.suffix.lower() in (".json", ".yaml", ".yml") or path.exists():
        if not path.is_file():
            raise SurfpatchError(f"{text}: no such camera file")
        return _read_file(path)
    try:
        fx, fy, cx, cy = (float(v) for v in text.split(","))
    except ValueError:
        raise SurfpatchError(f"--intrinsics {text!r}: expected FX,FY,CX,CY in pixels, or a camera file "
                             "(Open3D .json, ROS camera_info .yaml)") from None
    return {"fx": fx, "fy": fy, "cx": cx, "cy": cy}


def _read_file(path):
    try:
        raw = path.read_text()
        if path.suffix.lower() == ".json":
            return _open3d_json(json.loads(raw))
        from ruamel.yaml import YAML
        return _ros_yaml(YAML(typ="safe", pure=True).load(raw))
    except SurfpatchError:
        raise
    except Exception as exc:     # json, YAML and type errors alike: one line that names the file
        raise SurfpatchError(f"{path}: not a camera file ({type(exc).__name__}: {str(exc).splitlines()[0][:120]})")


def _open3d_json(document):
    matrix = document["intrinsic_matrix"]
    if len(matrix) != 9:
        raise ValueError("intrinsic_matrix needs 9 numbers")
    return {"fx": matrix[0], "fy": matrix[4], "cx": matrix[6], "cy": matrix[7],       # column-major
            "width": document["width"], "height": document["height"]}


def _ros_yaml(document):
    matrix = document["camera_matrix"]["data"]
    if len(matrix) != 9:
        raise ValueError("camera_matrix needs 9 numbers")
    config = {"fx": matrix[0], "fy": matrix[4], "cx": matrix[2], "cy": matrix[5],       # row-major
              "width": document["image_width"], "height": document["image_height"]}
    model = document.get("distortion_model", "plumb_bob")
    coefficients = (document.get("distortion_coefficients") or {}).get("data") or []
    if any(coefficients):
        from surfpatch.codec import DISTORTION_MODELS
        if DISTORTION_MODELS.get(model) != len(coefficients):
            raise ValueError(f"distortion model {model} with {len(coefficients)} coefficients: surfpatch reads "
                             + ", ".join(f"{name} ({count})" for name, count in DISTORTION_MODELS.items()))
        config["distortion"] = [float(v) for v in coefficients]
        config["distortion_model"] = model
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in matrix):
        raise ValueError("camera_matrix holds a value that is not a finite number")
    return config
