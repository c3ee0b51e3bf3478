"""Type aliases shared by every module (imports nothing of vsplan)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

#: A float64 array; shapes and units are in each docstring.
Array = NDArray[np.float64]

__all__ = ["Array"]
