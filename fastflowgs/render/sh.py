"""Real spherical harmonics, degrees 0-3, in the 3DGS / gsplat convention.

The basis is the real SH *with* the Condon-Shortley phase, ordered k = l*l + l + m (m = -l..l), i.e.
Y_1 = (-C1 y, C1 z, -C1 x). Colours are `sum_k Y_k(d) c_k + 0.5`, clamped at 0 by the caller exactly as
gsplat's `rasterization()` does. Directions are normalised here (gsplat does too).
"""

from __future__ import annotations

import torch
from torch import Tensor

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


def num_sh_bases(degree: int) -> int:
    """Number of coefficients for SH up to `degree` (inclusive)."""
    return (degree + 1) ** 2


def sh_degree_from_bases(k: int) -> int:
    """Inverse of `num_sh_bases`; raises for a K that is not a perfect square in 1..16."""
    for d in range(4):
        if num_sh_bases(d) == k:
            return d
    raise ValueError(f"SH coefficient count K={k} is not one of 1, 4, 9, 16 (degrees 0-3)")


def sh_basis(degree: int, dirs: Tensor) -> Tensor:
    """Evaluate the real SH basis at (not necessarily unit) directions.

    dirs: [..., 3] -> [..., (degree+1)**2]. Differentiable w.r.t. dirs.
    """
    if not 0 <= degree <= 3:
        raise ValueError(f"sh degree must be in 0..3, got {degree}")
    assert dirs.shape[-1] == 3, dirs.shape
    d = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z = d.unbind(-1)
    out = [torch.full_like(x, SH_C0)]
    if degree >= 1:
        out += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        xy, yz, xz = x * y, y * z, x * z
        out += [
            SH_C2[0] * xy,
            SH_C2[1] * yz,
            SH_C2[2] * (2.0 * zz - xx - yy),
            SH_C2[3] * xz,
            SH_C2[4] * (xx - yy),
        ]
    if degree >= 3:
        out += [
            SH_C3[0] * y * (3.0 * xx - yy),
            SH_C3[1] * xy * z,
            SH_C3[2] * y * (4.0 * zz - xx - yy),
            SH_C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy),
            SH_C3[4] * x * (4.0 * zz - xx - yy),
            SH_C3[5] * z * (xx - yy),
            SH_C3[6] * x * (xx - 3.0 * yy),
        ]
    return torch.stack(out, dim=-1)


def eval_sh(degree: int, dirs: Tensor, coeffs: Tensor) -> Tensor:
    """Raw SH value sum_k Y_k(dirs) * coeffs_k (no +0.5, no clamp).

    dirs: [..., 3]; coeffs: [..., K, D] with K >= (degree+1)**2 (extra coefficients are ignored,
    as in gsplat when rendering at a lower active degree) -> [..., D].
    """
    nb = num_sh_bases(degree)
    if coeffs.shape[-2] < nb:
        raise ValueError(f"degree {degree} needs {nb} SH coefficients, got K={coeffs.shape[-2]}")
    basis = sh_basis(degree, dirs)  # [..., nb]
    return (basis.unsqueeze(-1) * coeffs[..., :nb, :]).sum(dim=-2)


def sh_to_color(degree: int, dirs: Tensor, coeffs: Tensor) -> Tensor:
    """gsplat's colour from SH: clamp_min(eval_sh + 0.5, 0). [..., 3], [..., K, D] -> [..., D]."""
    return torch.clamp_min(eval_sh(degree, dirs, coeffs) + 0.5, 0.0)
