"""
The bag tool reproduces its recorded outputs (`regression.CASES`) to 1e-12.

The recording was made by ``python test/bag/regression.py`` before the package was laid
out in layers; any change of a numerical result shows here, case by case and array by
array. Stamps, log times and status codes must be equal; values within 1e-12 of the
array's scale (NaN where the recording has NaN).
"""

import numpy as np
import pytest

from regression import CASES, needs_data, outputs, recorded, RECORDED

pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')


@pytest.mark.parametrize('name', list(CASES))
def test_process_reproduces_the_recorded_outputs(name, tmp_path):
    missing = needs_data(name)
    if missing:
        pytest.skip(f'{missing}: measured trial not found (../shared/data beside the project)')
    if not RECORDED.is_file():
        pytest.fail(f'{RECORDED}: the recording is missing')
    want, got = recorded(name), outputs(name, tmp_path)
    assert want, f'{name}: nothing recorded'
    assert sorted(got) == sorted(want)
    for key, ref in want.items():
        value = got[key]
        assert value.shape == ref.shape, key
        if ref.dtype.kind in 'iu':
            np.testing.assert_array_equal(value, ref, err_msg=key)
            continue
        np.testing.assert_array_equal(np.isnan(value), np.isnan(ref), err_msg=key)
        finite = np.isfinite(ref)
        scale = max(1.0, float(np.max(np.abs(ref[finite]), initial=0.0)))
        np.testing.assert_allclose(value[finite], ref[finite], rtol=0, atol=1e-12 * scale,
                                   err_msg=key)
