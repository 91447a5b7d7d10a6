"""Shared pytest fixtures (kept minimal: each package's tests add their own beside them)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def analytic_bundle_dir(tmp_path_factory):
    """A bundle with a closed-form (perfect) noise predictor, written once per session."""
    from tests.fixtures.bundles import make_analytic_bundle

    return make_analytic_bundle(tmp_path_factory.mktemp("analytic_bundle"))
