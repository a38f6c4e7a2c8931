"""Per-voxel MLP heads: density (sigmoid), language feature (size L), and the RGB spherical-harmonics variant.

Heads act on channels-last voxel features [..., C_dec] (nn.Linear over the last dim), so their outputs stay
channels-last; :class:`~langocc.model.LangOccNet` exposes them as [B, L, X, Y, Z] views of that storage.
"""
from __future__ import annotations

import torch
import torch.nn as nn

__all__ = ["HEAD_ACTIVATIONS", "MLP", "DensityHead", "LanguageHead", "SemiOrthogonalLinear", "SHColorHead", "sh_basis", "sh_to_rgb", "sh_n_coeffs"]


HEAD_ACTIVATIONS = {"relu": nn.ReLU, "softplus": nn.Softplus}
"""``model.head_activation`` -> the hidden layers' activation module."""


class MLP(nn.Module):
    """``n_hidden`` x (Linear + activation) then Linear to ``c_out`` (the authors' heads: 3 x 256, ReLU)."""

    def __init__(self, c_in: int, hidden: int, n_hidden: int, c_out: int, activation: str = "relu"):
        super().__init__()
        if activation not in HEAD_ACTIVATIONS:
            raise ValueError(f"head activation must be one of {sorted(HEAD_ACTIVATIONS)}, got {activation!r}")
        layers, c = [], c_in
        for _ in range(n_hidden):
            layers += [nn.Linear(c, hidden), HEAD_ACTIVATIONS[activation]()]
            c = hidden
        layers.append(nn.Linear(c, c_out))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)

    def hidden(self, x: torch.Tensor) -> torch.Tensor:
        """The activations before the output layer, ``z = MLP[:-1](x)`` [..., K] (K = ``hidden``, or ``c_in``
        without hidden layers), so that ``forward(x) == projection(z)``."""
        return self.net[:-1](x)

    @property
    def projection(self) -> nn.Linear:
        """The output layer ``psi = W z + b`` (affine, so it commutes with any weighted sum over voxels)."""
        return self.net[-1]


class DensityHead(MLP):
    """``V_sigma = sigmoid(MLP(x))`` in [0, 1]: [..., C] -> [...]."""

    def __init__(self, c_in: int, hidden: int, n_hidden: int, activation: str = "relu"):
        super().__init__(c_in, hidden, n_hidden, 1, activation)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(x)).squeeze(-1)


class SemiOrthogonalLinear(nn.Module):
    """Bias-free ``y = W z`` with ``W`` [c_out, c_in] semi-orthogonal: the Q factor of the QR decomposition of a free
    matrix (of its transpose when c_in > c_out), signs fixed by ``diag(R) > 0``. So ``W^T W = I`` when
    c_in <= c_out (``|W z| = |z|``) and ``W W^T = I`` otherwise (``|W z| <= |z|``). (QR rather than
    ``torch.nn.utils.parametrizations.orthogonal``, whose Householder map for non-square matrices returned W = 0
    after one optimizer step with torch 2.14.)"""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.in_features, self.out_features = c_in, c_out
        self.raw = nn.Parameter(torch.empty(c_out, c_in))
        nn.init.orthogonal_(self.raw)
        self.bias = None

    @property
    def weight(self) -> torch.Tensor:
        tall = self.out_features >= self.in_features
        q, r = torch.linalg.qr(self.raw if tall else self.raw.T)
        sign = torch.sign(torch.diagonal(r))
        q = q * torch.where(sign == 0, torch.ones_like(sign), sign)
        return q if tall else q.T

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return nn.functional.linear(z, self.weight)


class LanguageHead(MLP):
    """``V_psi = MLP(x)`` in R^L (unnormalised): [..., C] -> [..., L].

    ``bounded=True`` (``model.unit_features``): ``psi = W z / |z|`` with ``z = MLP[:-1](x)`` and a bias-free
    :class:`SemiOrthogonalLinear` ``W`` [L, K], so ``|psi| = 1`` when K <= L and ``|psi| <= 1`` otherwise. The
    output layer stays linear, so the factored rendering of :class:`~langocc.model.VoxelOutputs` still applies
    (the normalised ``z`` is its basis).
    """

    def __init__(self, c_in: int, hidden: int, n_hidden: int, feature_dim: int, bounded: bool = False,
                 activation: str = "relu"):
        super().__init__(c_in, hidden, n_hidden, feature_dim, activation)
        self.bounded = bool(bounded)
        if self.bounded:
            self.net[-1] = SemiOrthogonalLinear(self.net[-1].in_features, feature_dim)

    def hidden(self, x: torch.Tensor) -> torch.Tensor:
        z = self.net[:-1](x)
        return nn.functional.normalize(z, dim=-1) if self.bounded else z

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.projection(self.hidden(x)) if self.bounded else self.net(x)


def sh_n_coeffs(degree: int) -> int:
    """(degree + 1)^2 real SH basis functions per colour channel."""
    if not 0 <= degree <= 3:
        raise ValueError(f"sh_degree must be in 0..3, got {degree}")
    return (degree + 1) ** 2


def sh_basis(directions: torch.Tensor, degree: int) -> torch.Tensor:
    """Real spherical-harmonics basis Y_lm(d) (l <= degree <= 3) of unit directions [R, 3] -> [R, (degree+1)^2]
    (the standard Plenoxels / nerfstudio constants and ordering)."""
    x, y, z = directions.unbind(-1)
    out = [torch.full_like(x, 0.28209479177387814)]
    if degree >= 1:
        c1 = 0.4886025119029199
        out += [-c1 * y, c1 * z, -c1 * x]
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out += [1.0925484305920792 * xy, -1.0925484305920792 * yz, 0.31539156525252005 * (2 * zz - xx - yy),
                -1.0925484305920792 * xz, 0.5462742152960396 * (xx - yy)]
    if degree >= 3:
        out += [-0.5900435899266435 * y * (3 * xx - yy), 2.890611442640554 * xy * z,
                -0.4570457994644658 * y * (4 * zz - xx - yy), 0.3731763325901154 * z * (2 * zz - 3 * xx - 3 * yy),
                -0.4570457994644658 * x * (4 * zz - xx - yy), 1.445305721320277 * z * (xx - yy),
                -0.5900435899266435 * x * (xx - 3 * yy)]
    return torch.stack(out, dim=-1)


def sh_to_rgb(sh: torch.Tensor, directions: torch.Tensor, degree: int) -> torch.Tensor:
    """Colour of (rendered) SH coefficients [R, 3 K] seen along unit ``directions`` [R, 3]:
    ``rgb_c = sigmoid(sum_k sh[c K + k] Y_k(d))`` -> [R, 3] in (0, 1).

    Rendering note: all samples of a ray share its direction, so ``sum_i w_i (sh_i . Y(d)) = (sum_i w_i sh_i) .
    Y(d)`` exactly; the renderer accumulates the coefficients like any feature and the sigmoid is applied once per
    ray (after accumulation rather than per sample, as Plenoxels would).
    """
    k = sh_n_coeffs(degree)
    if sh.shape[-1] != 3 * k:
        raise ValueError(f"expected {3 * k} SH coefficients for degree {degree}, got {sh.shape[-1]}")
    basis = sh_basis(directions.to(sh.dtype), degree)  # (R, K)
    return torch.sigmoid((sh.view(-1, 3, k) * basis[:, None, :]).sum(-1))


class SHColorHead(MLP):
    """RGB baseline head: 3 (degree+1)^2 SH coefficients per voxel ([..., C] -> [..., 3K])."""

    def __init__(self, c_in: int, hidden: int, n_hidden: int, degree: int, activation: str = "relu"):
        super().__init__(c_in, hidden, n_hidden, 3 * sh_n_coeffs(degree), activation)
        self.degree = degree
        with torch.no_grad():  # start near grey: small coefficients
            self.net[-1].weight.mul_(0.1)
            self.net[-1].bias.zero_()
