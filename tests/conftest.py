"""Shared fixtures: a seeded random generator (test modules may override it locally)."""

import numpy as np
import pytest


@pytest.fixture
def rng() -> np.random.Generator:
    """A fresh, seeded generator per test: reproducible and order-independent."""
    return np.random.default_rng(20240607)


def pytest_collection_modifyitems(config, items):
    """Tests that start processes and cross Zenoh depend on a shared 2-core machine's
    scheduling (realtime clocks, watchdogs, restarts): a failure is re-run up to twice, and
    pytest's summary reports every re-run ("R"), so a flaky test stays visible. Numerical
    tests are never re-run."""
    if not config.pluginmanager.hasplugin("rerunfailures"):
        return
    for item in items:
        if item.get_closest_marker("network") is not None:
            item.add_marker(pytest.mark.flaky(reruns=2, reruns_delay=1))


@pytest.fixture
def router(tmp_path):
    """A `tubempc router` process listening on 127.0.0.1 (a free port): its endpoint; the
    router stopped after the test (clients: ``_zclient.client_config``)."""
    from services.common import ServiceProcess
    from services.launcher import free_port, service_argv

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = ServiceProcess("router", service_argv("router", "--listen", endpoint), tmp_path)
    try:
        yield endpoint
    finally:
        proc.stop()
