"""Fixtures shared by the stream tests."""

import numpy as np
import pytest

from kc_ros import load_model
from kc_ros.core.params import config_path
from kc_ros.studies.benchmark import make_fourbar_trial


@pytest.fixture(scope='module')
def fourbar():
    return load_model(config_path('fourbar.yaml'))


@pytest.fixture(scope='module')
def trial():
    """Times and four-bar markers with Gaussian noise, (201, 2, 3) (z = 0)."""
    truth, markers = make_fourbar_trial('gaussian', 0)
    return truth.t, np.concatenate([markers, np.zeros(markers.shape[:-1] + (1,))], axis=-1)
