"""Shared fixtures for the core (pure numpy) tests; no rclpy import here."""

import pytest

from uwb_relpose import Layout


@pytest.fixture(scope='session')
def paper_layout() -> Layout:
    """Return the paper's layout (section IV.C): 3 tags x 4 anchors, regular, 2.5 m edges."""
    return Layout.regular(2.5, 2.5)
