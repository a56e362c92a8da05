import pytest

from rishw.model import Geometry, Surface, uniform


@pytest.fixture(scope="session")
def horn_surface() -> Surface:
    return Surface()


@pytest.fixture(scope="session")
def uniform_surface() -> Surface:
    return Surface(feed=uniform(Geometry()))
