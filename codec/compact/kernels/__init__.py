"""The compact profile's compiled kernels (numba, ``nogil``): the coarse-to-fine walk
(:mod:`.walk`, which fixes the context layout), the quantiser (:mod:`.quantiser`), the
context tree's growth (:mod:`.tree`), the rANS entropy coder (:mod:`.rans`) and the
base-85 and base-91 armour (:mod:`.radix`).  Only :mod:`surfpatch.codec.compact` imports
them, through the modules that drive them."""
