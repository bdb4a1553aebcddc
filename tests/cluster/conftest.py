"""The cluster tests run in .ci/run's long pass, against the machine's real PostgreSQL, RabbitMQ and Redis."""

from __future__ import annotations

import pytest

from tests.cluster.cluster import BROKERS, Cluster, cluster

# Short leases so that a vanished worker is noticed within seconds (the defaults are 2 s and 15 s).
FAST_LEASES = {"KEEPOUT_HEARTBEAT_S": "0.5", "KEEPOUT_LEASE_S": "8", "KEEPOUT_REPUBLISH_AFTER_S": "10"}


@pytest.fixture
def fresh_cluster(tmp_path) -> Cluster:
    with cluster(tmp_path, **FAST_LEASES) as running:
        yield running


@pytest.fixture(params=BROKERS)
def any_broker_cluster(request, tmp_path) -> Cluster:
    """The same test on RabbitMQ and on Redis (whose unacknowledged messages come back only after its
    visibility timeout: the leases and the reconciler, not the broker, recover a killed worker's job)."""
    with cluster(tmp_path, request.param, **FAST_LEASES) as running:
        yield running
