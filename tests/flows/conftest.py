"""One Prefect test harness (a temporary API server) for all flow tests: it takes several seconds to start."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def prefect_harness():
    from prefect.testing.utilities import prefect_test_harness

    # 180 s: on this 2-core machine at a load average of 15-18 (niced) a temporary server missed 20 s and once 120 s.
    with prefect_test_harness(server_startup_timeout=180):
        yield
