"""Export formats without an MEI model refuse fisheye cameras by name."""
from __future__ import annotations

import numpy as np
import pytest

from drivepose.errors import DriveposeError
from drivepose.export._common import distortion
from drivepose.model import Sensor


def test_mei_camera_is_refused_by_name():
    K = np.array([[133.6, 0, 69.5], [0, 133.6, 69.5], [0, 0, 1.0]])
    fisheye = Sensor("image_02", "camera", 140, 140, K, "mei", {"xi": 2.2, "k1": 0.02})
    with pytest.raises(DriveposeError, match="camera image_02 uses the mei model"):
        distortion(fisheye)
