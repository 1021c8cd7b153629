"""Sensor models: what a real scanner does to the ideal depth.

Each model maps the ideal render (z-depth in mm, NaN = no surface) and its geometry to
a measured frame, with a seeded ``numpy.random.Generator``; invalid = NaN.

* ``ideal``: the ray-cast depth itself.
* Both active sensors lose a pixel whose return signal, albedo * cos(incidence) /
  (z / 1 m)^2, is below ``min_signal``: dark, oblique or far surfaces.
* ``tof`` (time-of-flight, Azure-Kinect-like): Gaussian noise with
  sigma(z) = ``sigma_1m_mm`` * z / 1000 mm (3 mm at 1 m); flying pixels at depth edges
  (with ``flying_probability`` an edge pixel takes a value between the nearest and
  farthest surface around it); dropouts at grazing incidence (always below
  cos = ``grazing_cos``, with a linearly falling probability up to ``grazing_soft_cos``);
  invalid outside [``near_mm``, ``far_mm``].
* ``structured-light`` (Kinect-like): depth from a disparity d = f b / z, perturbed by
  ``disparity_sigma_px`` and quantised to 1/``subpixel`` pixel, so the depth steps grow
  as z^2 / (f b subpixel) (2.9 mm at 1 m, 26 mm at 3 m with the defaults) and a frame has
  only a few hundred distinct values; shadows where the projector, ``baseline_mm`` to
  the right of the camera, cannot see the surface; holes at depth edges (probability
  ``edge_hole_probability``); invalid outside [``near_mm``, ``far_mm``].

A depth edge is a pixel whose depth differs from a 4-neighbour's by more than
max(``edge_threshold_mm``, 3 % of its depth), or that borders a pixel with no surface.
"""

from dataclasses import asdict, dataclass

import numpy as np

from .names import SENSOR_NAMES

__all__ = ["IdealSensor", "ToFSensor", "StructuredLightSensor", "SENSORS", "depth_edges"]


def depth_edges(z, threshold_mm):
    """Boolean mask of depth-edge pixels of ``z`` (NaN = no surface)."""
    valid = ~np.isnan(z)
    filled = np.where(valid, z, np.inf)     # a missing neighbour is an infinite jump

    def jumps(a, b):
        with np.errstate(invalid="ignore"):  # inf - inf (both missing) is no edge
            return np.abs(a - b) > np.maximum(threshold_mm, 0.03 * np.minimum(a, b))

    edge = np.zeros(z.shape, bool)
    vertical = jumps(filled[1:], filled[:-1])
    edge[1:] |= vertical
    edge[:-1] |= vertical
    horizontal = jumps(filled[:, 1:], filled[:, :-1])
    edge[:, 1:] |= horizontal
    edge[:, :-1] |= horizontal
    return edge & valid


def _neighbourhood_extremes(z, where):
    """Min and max valid depth in the 3 x 3 neighbourhood of the pixels ``where``."""
    rows, cols = np.nonzero(where)
    padded = np.pad(z, 1, constant_values=np.nan)
    stack = np.stack([padded[rows + 1 + dr, cols + 1 + dc] for dr in (-1, 0, 1) for dc in (-1, 0, 1)])
    return np.nanmin(stack, axis=0), np.nanmax(stack, axis=0)   # the centre pixel is valid


def _range_mask(z, near_mm, far_mm):
    return np.where((z >= near_mm) & (z <= far_mm), z, np.nan)


@dataclass(frozen=True)
class IdealSensor:
    name = "ideal"

    def measure(self, render, rng):
        return render.depth_mm.copy()

    def describe(self):
        return {"model": self.name}


@dataclass(frozen=True)
class ToFSensor:
    sigma_1m_mm: float = 3.0
    near_mm: float = 250.0
    far_mm: float = 4000.0
    flying_probability: float = 0.5
    grazing_cos: float = 0.08
    grazing_soft_cos: float = 0.17
    edge_threshold_mm: float = 30.0
    min_signal: float = 0.02
    name = "tof"

    def sigma_mm(self, z_mm):
        return self.sigma_1m_mm * np.asarray(z_mm) / 1000.0

    def measure(self, render, rng):
        ideal = render.depth_mm
        z = ideal + rng.standard_normal(ideal.shape, dtype=np.float32) * self.sigma_mm(np.nan_to_num(ideal))
        edges = depth_edges(ideal, self.edge_threshold_mm)
        flying = edges & (rng.random(ideal.shape, dtype=np.float32) < self.flying_probability)
        low, high = _neighbourhood_extremes(ideal, flying)
        z[flying] = low + rng.random(low.shape) * (high - low)
        # Grazing incidence: certain dropout below grazing_cos, a falling chance above.
        ramp = (render.incidence_cos - self.grazing_cos) / (self.grazing_soft_cos - self.grazing_cos)
        dropped = rng.random(ideal.shape, dtype=np.float32) > np.clip(ramp, 0.0, 1.0)
        z[dropped | (render.signal() < self.min_signal)] = np.nan
        return _range_mask(z, self.near_mm, self.far_mm)

    def describe(self):
        return {"model": self.name, **asdict(self),
                "sigma_mm_at": {f"{d} mm": round(float(self.sigma_mm(d)), 3) for d in (500, 1000, 2000, 3000)}}


@dataclass(frozen=True)
class StructuredLightSensor:
    focal_px: float = 580.0
    baseline_mm: float = 75.0
    subpixel: int = 8
    disparity_sigma_px: float = 0.04
    near_mm: float = 450.0
    far_mm: float = 4000.0
    edge_hole_probability: float = 0.6
    edge_threshold_mm: float = 30.0
    min_signal: float = 0.06
    name = "structured-light"
    needs_projector = True

    def step_mm(self, z_mm):
        """Depth quantisation step at depth z: z^2 / (f b subpixel)."""
        return np.asarray(z_mm) ** 2 / (self.focal_px * self.baseline_mm * self.subpixel)

    def measure(self, render, rng):
        ideal = render.depth_mm
        fb = self.focal_px * self.baseline_mm
        disparity = fb / ideal + rng.standard_normal(ideal.shape, dtype=np.float32) * self.disparity_sigma_px
        quantised = np.round(disparity * self.subpixel) / self.subpixel
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(quantised > 0, fb / quantised, np.nan)
        z[render.shadow | (render.signal() < self.min_signal)] = np.nan
        holes = depth_edges(ideal, self.edge_threshold_mm) & (
            rng.random(ideal.shape, dtype=np.float32) < self.edge_hole_probability)
        z[holes] = np.nan
        return _range_mask(z, self.near_mm, self.far_mm)

    def describe(self):
        return {"model": self.name, **asdict(self),
                "step_mm_at": {f"{d} mm": round(float(self.step_mm(d)), 2) for d in (500, 1000, 2000, 3000)}}


SENSORS = dict(zip(SENSOR_NAMES, (IdealSensor, ToFSensor, StructuredLightSensor)))
