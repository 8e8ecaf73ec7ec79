"""The sort-based unique of integer arrays against np.unique itself."""

from __future__ import annotations

import numpy as np
import pytest

from vslam.geometry.int_sets import unique_ints, unique_ints_counts, unique_ints_inverse


@pytest.mark.parametrize("dtype", [np.int64, np.int32, np.uint8, np.bool_])
@pytest.mark.parametrize("n", [0, 1, 2, 7, 5000])
def test_unique_ints_equal_np_unique(dtype: type, n: int) -> None:
    rng = np.random.default_rng(n)
    high = 2 if dtype is np.bool_ else 40
    for x in (rng.integers(0, high, n).astype(dtype), (rng.integers(-20, 20, n) if dtype in (np.int64, np.int32)
                                                       else rng.integers(0, high, n)).astype(dtype)):
        u = unique_ints(x)
        np.testing.assert_array_equal(u, np.unique(x))
        assert u.dtype == np.unique(x).dtype
        u, inv = unique_ints_inverse(x)
        u_ref, inv_ref = np.unique(x, return_inverse=True)
        np.testing.assert_array_equal(u, u_ref)
        np.testing.assert_array_equal(inv, inv_ref)
        assert inv.dtype == inv_ref.dtype
        u, c = unique_ints_counts(x)
        u_ref, c_ref = np.unique(x, return_counts=True)
        np.testing.assert_array_equal(u, u_ref)
        np.testing.assert_array_equal(c, c_ref)


def test_unique_ints_refuses_floats() -> None:
    with pytest.raises(ValueError, match="integer"):
        unique_ints(np.array([1.0, np.nan]))
