"""The recorder's preallocated series (mpc_needle.experiments.series_buffer) against np.array of the same values
in a list (what the recorder built before): the same arrays, dtypes and shapes, bitwise (the values are copied,
not computed)."""

import numpy as np
import pytest

from mpc_needle.experiments.series_buffer import SeriesBuffer


def test_the_arrays_are_those_of_a_list_of_the_values():
    rng = np.random.default_rng(0)
    values = {"f": [float(x) for x in rng.normal(size=21)], "i": [int(i) for i in range(21)],
              "b": [bool(x > 0) for x in rng.normal(size=21)], "v": list(rng.normal(size=(21, 3))),
              "m": list(rng.normal(size=(21, 4, 3))), "widened": [0] * 5 + [0.5] * 16}
    buf = SeriesBuffer([*values, "empty"], capacity=4)  # grown four times
    for k in range(21):
        for name, vs in values.items():
            buf.append(name, vs[k])
    out = buf.arrays()
    assert list(out) == [*values, "empty"]
    for name, vs in values.items():
        expect = np.array(vs)
        assert out[name].dtype == expect.dtype and out[name].shape == expect.shape
        assert np.array_equal(out[name], expect)
    assert out["empty"].shape == (0,) and out["empty"].dtype == np.array([]).dtype
    assert buf.rows("v") == 21 and np.array_equal(buf.last("v"), values["v"][-1])


def test_rows_are_copies_and_shapes_are_kept():
    buf = SeriesBuffer(["v"])
    row = np.zeros(3)
    buf.append("v", row)
    row[0] = 1.0  # the buffer holds its own copy
    assert buf.arrays()["v"][0, 0] == 0.0
    with pytest.raises(ValueError, match="'v'"):
        buf.append("v", np.zeros(4))
    with pytest.raises(IndexError, match="'w'"):
        SeriesBuffer(["w"]).last("w")
