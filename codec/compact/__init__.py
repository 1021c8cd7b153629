"""The compact profile: error-bounded, entropy-coded records that stay ASCII.

A compact record is two lines of text::

    surfpatch-compact/3 mode=bound shape=480x640 k1=1.0 k2=1.0 max_error=1.0 relative_error=0.0 unit=1.0
        frame=key effort=fast bytes=35118 crc32=98ccf32b
    <payload: the binary payload in base 91 (:mod:`..armour`)>

(the header is one line; it is folded here).  The first line names the format and
version and every codec setting, and which effort made the record; ``bytes`` is
the length of the binary payload and ``crc32`` the CRC-32 of the header line before
it followed by the payload, so a truncated or corrupted record (settings included)
is rejected, never decoded to a wrong grid.  Optional header words
are ``origin=x,y`` and ``pose=<16 numbers>`` (only when not the defaults), for a
temporal frame ``frame=delta ref=<crc32 of the reference frame's payload>``, and for a
pinhole depth frame its camera: ``camera=fx,fy,cx,cy`` (pixels; the image size is the
shape), then ``distortion=k1,k2,...`` with ``distortion_model=NAME`` when the model is
not plumb_bob (:mod:`..camera`: 5, 8 or 4 coefficients), ``depth_scale=S`` (the source's
units per metre, when not 1000) and ``frame_id=NAME`` when it has them.  Numbers are
Python's shortest round-trip repr, so a camera reads back exactly.

**Error-bounded mode** (``mode=bound``).  Every valid sample decodes within
``max(max_error, relative_error * |z|)`` millimetres of the input, by construction:

1. *Levels.*  The distinct input values (in integer ``unit``\\ s: 1 mm for integer-mm
   frames, ``max_error / 8`` otherwise) are covered greedily by the fewest
   reconstruction levels that keep every value within its bound, each at the
   count-weighted mean of the values it covers (more levels where the fewest would
   leave a larger RMSE than a uniform quantiser's: :func:`.kernels.quantiser.cover_levels`); each
   sample becomes the index of its nearest level.  With bound 0 the levels are the distinct
   values themselves, a per-frame dictionary: a Kinect frame has a few hundred.
2. *Walk* (:mod:`.kernels.walk`).  The index image is coded coarse to fine, like an
   integer lifting scheme without the update step: each step halves the stride along
   one axis, and each new sample is predicted from its two neighbours on the coarser
   lattice (their mean when both are valid, the valid one otherwise).  The mask is
   coded in the same walk, before the value: a sample's validity against what its
   neighbours foretell (exceptions where they agree are sent as gaps, the rest bit
   by bit).  Residuals are coded in contexts of how much the two neighbours differ
   and of the stride, so a flat wall and a depth edge get different models.  Every
   context depends only on the coarser lattice, so the decoder knows each sample's
   context when the walk reaches it and decodes its token there.
3. *Entropy coding* (:mod:`.entropy`).  The payload is two sections: the *head*
   (first sample and levels, mask exception gaps, the other mask flags), coded
   stream by stream, then the residuals in walk order.

**Effort** (``effort=fast|max``, format 3).  At ``fast`` the residual contexts are
the fixed ones above.  At ``max`` the encoder learns a context tree for the frame
over richer properties of each sample (:mod:`.contexts`: also the sizes of the
residuals just coded around it), and the tree goes in the payload as a section
between the head and the residuals.  The decoder reads the effort from the header.

**Formats.**  Format 3 (surfpatch 0.5) is format 2 (0.2 - 0.4) with the base-91
armour instead of base 85 (23.1 % over the bytes instead of 25 %), the ``effort``
word and effort max, and at either effort: the uncertain mask flags in contexts of
the validity of the samples coded before them in their step (``walk.FLAG_CONTEXTS``),
the residual section's tables with one count for all contexts (the walk gives each
value its context), and the mask gaps sent without a sign bit.  Both are read;
``version=2`` writes format 2 byte for byte as 0.4 did, for readers that predate 3
(its codec id is ``surfpatch.compact.v2``).

Invalid samples stay invalid: the mask round-trips exactly.

**Temporal frames** (``frame=delta``): the same walk, but a sample that was valid in
the reference frame (the previous decoded frame of the same sensor) is predicted
from the reference value instead, in contexts of how far the reference is from the
spatial prediction; a sample's expected validity is the reference's.  A key frame
is sent every ``key_interval`` frames and whenever the stream cannot vouch for the
reference, so a lost record costs at most one group.

**Transform mode** (``mode=dft|dct|dwt``): the paper's per-row transforms, kept
coefficients and Q rule (:mod:`.quality`), with every coefficient quantised to the
same decimal the paper record prints (``precision``) and entropy-coded in contexts
of its frequency instead of written as text.  It decodes to exactly the grid the
paper record decodes to, at a fraction of the size.
"""

import itertools

import numpy as np

from ..grid import Grid
from ..names import EFFORTS
from .frames import decode_compact, encode_compact
from .header import FORMAT, CompactHeader, parse_compact_header, seal_record
from .levels import MAX_LEVELS
from .streams import TemporalDecoder, TemporalEncoder

__all__ = ["FORMAT", "CompactHeader", "encode_compact", "decode_compact", "parse_compact_header", "seal_record",
           "TemporalEncoder", "TemporalDecoder", "MAX_LEVELS", "warm_up"]


def warm_up() -> None:
    """Load (or, the first time, compile: several seconds) the compiled kernels, so
    the first real frame is not the slow one.  The daemons call it before READY."""
    z = np.array([[500.0, 501.0, np.nan], [502.0, 503.0, 504.0]])
    # Float and uint16 frames (a depth camera's take their own scan), lossless and
    # bounded (each places its levels with other kernels), key and delta frames, at
    # every effort (a reload may change it).
    grids = (Grid(z), Grid.of_depth(np.nan_to_num(z).astype(np.uint16), 1.0, 1.0))
    for grid in grids:
        for max_error_mm, effort in itertools.product((0.0, 1.0), EFFORTS):
            encoder, decoder = TemporalEncoder(max_error_mm, key_interval=2, effort=effort), TemporalDecoder()
            for _ in range(2):
                decoder.decode(encoder.encode(grid))
