"""What the environment hands a policy each step: one image per camera, and the robot state it asks for.

``{camera_name: H x W x 3 uint8}``, rendered at the protocol's size and oriented as the protocol
says (OpenVLA's 180-degree rotation is applied by the environment layer), plus, for each name in
the protocol's ``state``, robosuite's observation of that name (``robot0_eef_pos``: float64 of
shape (3,), ...), read from the same observation as the images.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

Frames = Mapping[str, np.ndarray]
