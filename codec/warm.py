"""Load (or, the first time, compile) every compiled kernel of the codec."""

from .compact import warm_up as warm_up_compact
from .densification import warm_up as warm_up_densify

__all__ = ["warm_up"]


def warm_up(densify: bool = True) -> None:
    """The compact profile's kernels and (``densify``) the densifier's, each for every
    kind of input it compiles for, so the first real frame is not the slow one (a
    cold numba cache compiles for several seconds).  The daemons call it before
    READY; the encoder, which never densifies, with ``densify=False``."""
    warm_up_compact()
    if densify:
        warm_up_densify()
