"""A recording's ``/tf`` and ``/tf_static``: where its camera was, frame by frame.

ROS keeps poses as a tree of transforms (``tf2_msgs/TFMessage``: each a parent
``header.frame_id``, a ``child_frame_id``, a translation in metres and a unit
quaternion, stamped; static ones hold for ever).  :class:`TransformTree` collects them
and answers where a frame was at a time, in the tree's root frame (or ``world``)::

    tree = TransformTree()
    tree.add(parent, child, stamp_ns, translation_m, quaternion_xyzw, static=False)
    tree.pose_mm("camera_depth_optical_frame", stamp_ns)    # 4 x 4 camera-to-world, mm, or None

A dynamic transform is taken at the latest stamp at or before the time asked for (the
first one before it starts), as tf2 would interpolate between the two it lies between
for a time inside them; within a scanner's frame period the difference is the motion
of a few ms, and the stamps of a camera's depth and of its pose usually coincide.  A
chain that loops, or is longer than :data:`MAX_DEPTH`, is no pose.
"""

import bisect

import numpy as np

from surfpatch.daemon.poses import pose_mm

__all__ = ["TransformTree", "MAX_DEPTH", "MAX_TRANSFORMS"]

#: The deepest chain followed from a frame to the root.
MAX_DEPTH = 64
#: The most transforms kept (a recording at 1 kHz for 15 minutes): beyond it they are counted.
MAX_TRANSFORMS = 1_000_000


class TransformTree:
    """Stamped and static transforms, child to parent (see the module doc)."""

    def __init__(self, world: "str | None" = None) -> None:
        self.world = world
        self.static: "dict[str, tuple[str, np.ndarray]]" = {}
        self.dynamic: "dict[str, tuple[list[int], list[str], list[np.ndarray]]]" = {}
        self.kept, self.refused = 0, 0

    def add(self, parent: str, child: str, stamp_ns: int, translation_m, quaternion_xyzw, static: bool) -> None:
        """Keep one transform (parent <- child); one that is not a rigid transform, or
        past :data:`MAX_TRANSFORMS`, is counted in ``refused``."""
        matrix = pose_mm(translation_m, quaternion_xyzw)
        parent, child = parent.lstrip("/"), child.lstrip("/")
        if matrix is None or not parent or not child or parent == child or self.kept >= MAX_TRANSFORMS:
            self.refused += 1
            return
        self.kept += 1
        if static:
            self.static[child] = (parent, matrix)
            return
        stamps, parents, matrices = self.dynamic.setdefault(child, ([], [], []))
        index = bisect.bisect_right(stamps, stamp_ns)
        stamps.insert(index, stamp_ns)
        parents.insert(index, parent)
        matrices.insert(index, matrix)

    def _parent(self, child: str, stamp_ns: int) -> "tuple[str, np.ndarray] | None":
        if child in self.dynamic:
            stamps, parents, matrices = self.dynamic[child]
            index = max(0, bisect.bisect_right(stamps, stamp_ns) - 1)
            return parents[index], matrices[index]
        return self.static.get(child)

    def pose_mm(self, frame: str, stamp_ns: int) -> "np.ndarray | None":
        """``frame``'s camera-to-world pose (mm) at ``stamp_ns``: up the tree to
        ``world`` (or the root); None when the frame is not in the tree, ``world`` is
        not above it, or the chain loops."""
        frame = frame.lstrip("/")
        pose, seen = np.eye(4), {frame}
        for _ in range(MAX_DEPTH):
            if frame == self.world:
                return pose
            step = self._parent(frame, stamp_ns)
            if step is None:
                return pose if self.world is None and len(seen) > 1 else None
            frame, matrix = step
            if frame in seen:
                return None
            seen.add(frame)
            pose = matrix @ pose
        return None
