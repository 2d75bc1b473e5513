"""The volume's geometry and timing, and its checks."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mpc_needle.errors import ParameterError
from mpc_needle.ultrasound.volume import Volume


def _volume(**kw):
    args = dict(data=np.zeros((4, 5, 6), np.uint8), spacing_m=[4e-4, 5e-4, 6e-4], origin_m=[0.01, -0.02, 0.03],
                direction=Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix(), slice_times_s=np.linspace(1, 1.3, 4),
                arrival_s=1.5)
    args.update(kw)
    return Volume(**args)


def test_world_and_index_are_inverse_and_follow_itks_convention():
    v = _volume()
    ijk = np.array([[0.0, 0.0, 0.0], [5.0, 4.0, 3.0], [1.5, 2.25, 0.5]])
    # ITK: physical point = origin + direction @ (spacing * index); exact up to rounding
    expected = v.origin_m + (ijk * v.spacing_m) @ v.direction.T
    np.testing.assert_allclose(v.world(ijk), expected, rtol=0, atol=1e-15)
    np.testing.assert_allclose(v.index(v.world(ijk)), ijk, rtol=0, atol=1e-9)
    assert v.shape_ijk == (6, 5, 4)
    assert v.capture_s == pytest.approx(1.15, abs=1e-12)  # the middle of the sweep


@pytest.mark.parametrize("field, value", [("data", np.zeros((4, 5, 6))), ("spacing_m", [1e-4, 0.0, 1e-4]),
                                          ("origin_m", [0, np.nan, 0]), ("direction", np.eye(3) * 2),
                                          ("slice_times_s", np.array([0, 2, 1, 3.0])), ("arrival_s", 1.0)])
def test_bad_volumes_are_refused_by_field(field, value):
    with pytest.raises(ParameterError, match=field):
        _volume(**{field: value})
