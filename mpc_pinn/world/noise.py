"""The random stream behind the stochastic disturbances, independent of how it is queried.

Every stochastic model draws only from the ``numpy.random.Generator`` given to its
``reset(rng)``, so equal seeds give identical sequences. It draws through a
:class:`NormalStream`, read strictly in order whatever times are queried, so a sample depends
only on the seed and the time it belongs to.
"""

from __future__ import annotations

import numpy as np

__all__ = ["NormalStream"]

# Normals are drawn in blocks of this many rows; the size is fixed, and so part of every seed's
# samples: changing it changes every random wind and force.
_BLOCK = 512


class NormalStream:
    """An endless sequence of i.i.d. zero-mean normal rows, read strictly in order.

    Rows are ``factor @ z`` with z standard normal, so their covariance is factor factorᵀ. The
    transform is applied to whole fixed-size blocks: per-query products of different sizes can
    differ in the last bit, which would make samples depend on the query pattern.

    Args:
        rng: Generator owned by the stream from now on.
        dim: Length of a row.
        factor: (dim, dim) transform of each standard-normal row; None for the identity.
    """

    def __init__(
        self, rng: np.random.Generator, dim: int, factor: np.ndarray | None = None
    ) -> None:
        self._rng = rng
        self._dim = dim
        self._factor_t = None if factor is None else np.ascontiguousarray(factor.T)
        self._buf = np.empty((0, dim))
        self._pos = 0

    def take(self, n: int) -> np.ndarray:
        """Return the next ``n`` rows, shape (n, dim)."""
        parts: list[np.ndarray] = []
        while n > 0:
            if self._pos == self._buf.shape[0]:
                self._buf = self._rng.standard_normal((_BLOCK, self._dim))
                if self._factor_t is not None:
                    self._buf = self._buf @ self._factor_t
                self._pos = 0
            k = min(n, self._buf.shape[0] - self._pos)
            parts.append(self._buf[self._pos : self._pos + k])
            self._pos += k
            n -= k
        if len(parts) == 1:
            return parts[0]
        return np.concatenate(parts) if parts else np.empty((0, self._dim))
