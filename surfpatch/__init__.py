"""surfpatch: streaming 3-D surface patch compression.

Subpackages: :mod:`surfpatch.codec` (the codec), :mod:`surfpatch.daemon` (encoder and
receiver daemons), :mod:`surfpatch.simulators` (synthetic scanners).
"""

__version__ = "0.6.0"
