"""One registry of robust losses, in scipy's convention.

For a residual r scaled by f_scale, q = (r / f_scale)^2: the cost is rho(q) (what
`scipy.optimize.least_squares(loss=name)` minimises, times f_scale^2 / 2) and the IRLS weight
is rho'(q), so weighted Gauss-Newton steps and scipy's robust TRF agree on the optimum.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass(frozen=True)
class Loss:
    name: str
    rho: Callable[[np.ndarray], np.ndarray]
    weight: Callable[[np.ndarray], np.ndarray]

    def cost(self, r: np.ndarray, f_scale: float) -> np.ndarray:
        """rho((r / f_scale)^2) elementwise."""
        return self.rho((np.asarray(r) / f_scale) ** 2)

    def weights(self, r: np.ndarray, f_scale: float) -> np.ndarray:
        """IRLS weights rho'((r / f_scale)^2) elementwise."""
        return self.weight((np.asarray(r) / f_scale) ** 2)


LOSSES: dict[str, Loss] = {
    "linear": Loss("linear", lambda q: q, lambda q: np.ones_like(q)),
    "soft_l1": Loss("soft_l1", lambda q: 2.0 * (np.sqrt(1.0 + q) - 1.0),
                    lambda q: 1.0 / np.sqrt(1.0 + q)),
    "huber": Loss("huber", lambda q: np.where(q <= 1, q, 2.0 * np.sqrt(q) - 1.0),
                  lambda q: np.where(q <= 1, 1.0, 1.0 / np.sqrt(np.maximum(q, 1e-300)))),
    "cauchy": Loss("cauchy", lambda q: np.log1p(q), lambda q: 1.0 / (1.0 + q)),
}


def get_loss(name: str) -> Loss:
    try:
        return LOSSES[name]
    except KeyError:
        raise ValueError(f"unknown loss '{name}' (one of {', '.join(LOSSES)})") from None
