"""What the environment hands a policy each step: one image per camera.

``{camera_name: H x W x 3 uint8}``, rendered at the protocol's size and oriented as the protocol
says (OpenVLA's 180-degree rotation is applied by the environment layer).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

Frames = Mapping[str, np.ndarray]
