"""The output of a volume-rendering call."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch


@dataclass
class RenderResult:
    """Rendered quantities per ray.

    features: (R, C) ``sum_i w_i psi_i`` (not normalised; the losses normalise).
    depth: (R,) ``sum_i w_i t_i`` (distance along the unit ray direction, metres; divide by ``opacity`` for the
        expected termination distance given that the ray terminates).
    opacity: (R,) ``sum_i w_i = 1 - T_final``.
    weights: (R, n_samples) ``w_i`` (dense; the fast path fills it too, it is cheap).
    t: (R, n_samples) sample distances.
    n_feature_samples: how many samples had their features looked up (R * n_samples for the reference).
    """

    features: torch.Tensor
    depth: torch.Tensor
    opacity: torch.Tensor
    weights: Optional[torch.Tensor] = None
    t: Optional[torch.Tensor] = None
    n_feature_samples: int = 0
