import numpy as np
import pytest

from o3dtrack.robot import ArmModel


@pytest.fixture(scope="session")
def arm():
    return ArmModel.load()


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
