"""``libero_ivra.hub`` under its former name: one module object, so its process-wide offline state is shared.

Locating checkpoints and weights is resource resolution, above the run spec (``libero_ivra.hub``,
``libero_ivra.checkpoints``); model code may keep importing it from here.
"""

import sys

from libero_ivra import hub as _hub

sys.modules[__name__] = _hub
