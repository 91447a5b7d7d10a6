"""Fixtures of the deploy tests: one real ``modiff serve`` on loopback for the whole session."""

from __future__ import annotations

import pytest

from tests.deploy.helpers import make_test_bundle, running_server


@pytest.fixture(scope="session")
def deploy_bundle(tmp_path_factory):
    """A bundle the test servers load (the analytic fixture bundle, or the shipped one)."""
    return make_test_bundle(tmp_path_factory.mktemp("deploy_bundle"))


@pytest.fixture(scope="session")
def modiff_server(deploy_bundle, tmp_path_factory):
    """``modiff serve`` on free loopback ports, ready; stopped (SIGTERM, then SIGKILL) at the end."""
    workdir = tmp_path_factory.mktemp("modiff_server")
    with running_server(deploy_bundle, workdir) as server:
        yield server
