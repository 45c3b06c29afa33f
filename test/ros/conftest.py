"""Fixtures shared by the node tests."""

import numpy as np
import pytest

from kc_ros.studies.benchmark import make_fourbar_trial


@pytest.fixture(scope='module')
def trial():
    """Four-bar markers with Gaussian noise, shape (201, 2, 3) (z = 0)."""
    _, markers = make_fourbar_trial('gaussian')
    return np.concatenate([markers, np.zeros(markers.shape[:2] + (1,))], axis=2)
