"""surfpatch.simulators: synthetic depth-frame scanners built on open3d ray casting."""
