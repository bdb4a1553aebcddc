"""The cluster tests run in .ci/run's long pass, against the machine's real PostgreSQL and RabbitMQ."""

from __future__ import annotations

import pytest

from tests.cluster.cluster import Cluster, cluster

# Short leases so that a vanished worker is noticed within seconds (the defaults are 2 s and 15 s).
FAST_LEASES = {"KEEPOUT_HEARTBEAT_S": "0.5", "KEEPOUT_LEASE_S": "8", "KEEPOUT_REPUBLISH_AFTER_S": "10"}


@pytest.fixture
def fresh_cluster(tmp_path) -> Cluster:
    with cluster(tmp_path, **FAST_LEASES) as running:
        yield running
