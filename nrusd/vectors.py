"""Small vector helpers shared by the pipeline packages."""
import numpy as np


def norms(vectors: np.ndarray) -> np.ndarray:
    """(...,) Euclidean norms of ``vectors (..., 3)``, NaN where a component is.

    The same sums, bit for bit, as ``np.linalg.norm(vectors, axis=-1)``,
    without numpy's reduction over an axis of three, which costs several
    times more than the arithmetic on the rope pipeline's many small arrays.
    """
    if vectors.shape[-1] != 3:
        raise ValueError(f"norms() takes 3-vectors, got shape {vectors.shape}")
    x, y, z = vectors[..., 0], vectors[..., 1], vectors[..., 2]
    return np.sqrt(x * x + y * y + z * z)
