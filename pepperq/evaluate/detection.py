"""Detection P-R/F1 and quality confusion: :mod:`pepperq.detect.metrics`, re-exported under ``evaluate``.

Training selects checkpoints by these metrics, so they live below ``evaluate`` in ``pepperq.detect``.
"""

from pepperq.detect.metrics import *  # noqa: F401,F403
from pepperq.detect.metrics import __all__  # noqa: F401
