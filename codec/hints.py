"""The type names the codec's annotations share: numpy arrays by what they hold."""

from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["Array", "FloatArray", "BoolArray", "IntArray"]

#: Any numpy array (a depth frame as it came: uint16 or float).
Array = npt.NDArray[Any]
#: Float64 samples: depths in mm, NaN for invalid.
FloatArray = npt.NDArray[np.float64]
#: A mask.
BoolArray = npt.NDArray[np.bool_]
#: Integer samples (levels, indices, counts).
IntArray = npt.NDArray[np.integer[Any]]
