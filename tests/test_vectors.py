import numpy as np
import pytest

from nrusd.vectors import norms


def test_norms_are_numpys_bit_for_bit_and_keep_nan():
    rng = np.random.default_rng(4)
    vectors = rng.normal(scale=[1e-3, 1.0, 1e3], size=(50, 7, 3))
    vectors[3, 2, 1] = np.nan
    expected = np.linalg.norm(vectors, axis=-1)
    np.testing.assert_array_equal(norms(vectors), expected)
    np.testing.assert_array_equal(norms(vectors[:, ::2, ::-1]), np.linalg.norm(vectors[:, ::2, ::-1], axis=-1))
    assert np.isnan(norms(vectors)[3, 2])
    with pytest.raises(ValueError, match="3-vectors"):
        norms(np.ones((4, 2)))
