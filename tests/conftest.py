"""Shared fixtures."""

from collections.abc import Callable

import pytest

from maglev_twin.model.parameters import Parameters, parameters_from_dict


@pytest.fixture
def with_delta() -> Callable[[float], Parameters]:
    """Factory: Table 1 with the CoM a height delta (m) above the magnet plane."""
    return lambda delta: parameters_from_dict({"geometry": {"delta": delta}})
