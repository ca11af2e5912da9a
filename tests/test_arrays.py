import numpy as np

from lidar_fg.arrays import unique_keys


def test_unique_keys_matches_numpy():
    rng = np.random.default_rng(0)
    for n in (0, 1, 7, 10_000):
        k = rng.integers(-50, 50, n).astype(np.int64)
        u, i, inv, c = unique_keys(k, True, True, True)
        u2, i2, inv2, c2 = np.unique(k, return_index=True, return_inverse=True, return_counts=True)
        np.testing.assert_array_equal(u, u2)
        np.testing.assert_array_equal(i, i2)
        np.testing.assert_array_equal(inv, inv2.ravel())
        np.testing.assert_array_equal(c, c2)
        np.testing.assert_array_equal(unique_keys(k), u2)
