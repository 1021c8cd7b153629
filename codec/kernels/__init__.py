"""The codec's compiled kernels outside the compact profile (numba, ``nogil``):
densification along the planes' gaps (:mod:`.densify`) and the undistortion of a
camera's pixels (:mod:`.rays`)."""
