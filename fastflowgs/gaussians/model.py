"""The torch Gaussian model: a set of 3D Gaussians as leaf tensors, with PLY conversion and init from points.

Parameters (N Gaussians, B = (degree + 1)^2 SH bases), all leaf tensors so an optimiser owns them::

    means           [N, 3]      world position (m)
    quats           [N, 4]      rotation wxyz (normalised by the renderer)
    log_scales      [N, 3]      log standard deviations (m)
    opacity_logits  [N]         pre-sigmoid opacity
    sh0             [N, 1, 3]   degree-0 SH coefficient (f_dc)
    shN             [N, B-1, 3] higher SH bands (empty for degree 0)

plus the non-trainable ``instance`` column ``[N]`` int32 (0 = static). Renderer inputs come from
:meth:`GaussianSet.render_args` (activated scales and opacities, SH concatenated).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from fastflowgs.render.sh import SH_C0, num_sh_bases

from .ply import GaussianArrays

PARAM_NAMES = ("means", "quats", "log_scales", "opacity_logits", "sh0", "shN")


def rgb_to_sh0(rgb: Tensor | np.ndarray):
    """Colour in [0, 1] -> degree-0 SH coefficient (the renderer adds 0.5)."""
    return (rgb - 0.5) / SH_C0


def sh0_to_rgb(sh0: Tensor | np.ndarray):
    return sh0 * SH_C0 + 0.5


@dataclass
class GaussianSet:
    """N Gaussians as tensors; ``params`` holds the optimisable leaves by name (see module docstring)."""

    params: dict[str, Tensor]  # PARAM_NAMES, plus any extra per-row tensors [N, ...] (carried by every row operation)
    instance: Tensor  # [N] int32

    def __post_init__(self) -> None:
        n = self.params["means"].shape[0]
        want = {"means": (n, 3), "quats": (n, 4), "log_scales": (n, 3), "opacity_logits": (n,)}
        for name, shape in want.items():
            assert tuple(self.params[name].shape) == shape, f"{name}: {tuple(self.params[name].shape)} != {shape}"
        assert self.params["sh0"].shape == (n, 1, 3), self.params["sh0"].shape
        assert self.params["shN"].ndim == 3 and self.params["shN"].shape[0] == n, self.params["shN"].shape
        assert self.instance.shape == (n,), self.instance.shape

    # -- accessors -------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.params["means"].shape[0])

    @property
    def means(self) -> Tensor:
        return self.params["means"]

    @property
    def sh_degree(self) -> int:
        return round((self.params["shN"].shape[1] + 1) ** 0.5) - 1

    @property
    def device(self) -> torch.device:
        return self.params["means"].device

    @property
    def dtype(self) -> torch.dtype:
        return self.params["means"].dtype

    def scales(self) -> Tensor:  # [N, 3]
        return torch.exp(self.params["log_scales"])

    def opacities(self) -> Tensor:  # [N]
        return torch.sigmoid(self.params["opacity_logits"])

    def sh(self) -> Tensor:  # [N, B, 3]
        return torch.cat([self.params["sh0"], self.params["shN"]], dim=1)

    def render_args(self) -> dict[str, Tensor]:
        """Keyword arguments for ``fastflowgs.render.rasterize`` (means, quats, scales, opacities, colors)."""
        return dict(means=self.params["means"], quats=self.params["quats"], scales=self.scales(),
                    opacities=self.opacities(), colors=self.sh())

    def requires_grad_(self, flag: bool = True, names: tuple[str, ...] = PARAM_NAMES) -> GaussianSet:
        for name in names:
            self.params[name].requires_grad_(flag)
        return self

    # -- construction / conversion ---------------------------------------------------------------------------
    @staticmethod
    def empty(sh_degree: int, device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32) -> GaussianSet:
        z = GaussianArrays(np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 3)), np.zeros(0),
                           np.zeros((0, num_sh_bases(sh_degree), 3)))
        return GaussianSet.from_arrays(z, device=device, dtype=dtype)

    @staticmethod
    def from_arrays(g: GaussianArrays, device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32,
                    instance: int | None = None) -> GaussianSet:
        """Tensors from plain arrays; ``extras["instance"]`` (or ``instance``) fills the instance column."""

        def t(a: np.ndarray) -> Tensor:
            return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype, device=device).clone()

        n = len(g)
        params = {"means": t(g.means), "quats": t(g.quats), "log_scales": t(g.log_scales),
                  "opacity_logits": t(g.opacity_logits), "sh0": t(g.sh[:, :1]), "shN": t(g.sh[:, 1:])}
        if instance is not None:
            inst = torch.full((n,), int(instance), dtype=torch.int32, device=device)
        elif "instance" in g.extras:
            inst = torch.as_tensor(g.extras["instance"].astype(np.int32), device=device)
        else:
            inst = torch.zeros(n, dtype=torch.int32, device=device)
        return GaussianSet(params, inst)

    def to_arrays(self) -> GaussianArrays:
        """Plain float32 arrays (detached, on the CPU) with ``extras["instance"]``."""
        p = {k: v.detach().cpu().to(torch.float32).numpy() for k, v in self.params.items()}
        return GaussianArrays(means=p["means"], quats=p["quats"], log_scales=p["log_scales"],
                              opacity_logits=p["opacity_logits"], sh=np.concatenate([p["sh0"], p["shN"]], axis=1),
                              extras={"instance": self.instance.cpu().numpy().astype(np.int32)})

    def clone(self) -> GaussianSet:
        """A detached deep copy (leaves keep their requires_grad flags)."""
        return GaussianSet({k: v.detach().clone().requires_grad_(v.requires_grad) for k, v in self.params.items()},
                           self.instance.clone())

    def index(self, idx: Tensor) -> GaussianSet:
        """A detached copy of the rows ``idx`` (bool mask [N] or int64 indices)."""
        return GaussianSet({k: v.detach()[idx].clone() for k, v in self.params.items()}, self.instance[idx].clone())

    @staticmethod
    def cat(sets: list[GaussianSet]) -> GaussianSet:
        """Concatenate detached copies (all sets must share the SH degree)."""
        assert sets, "cat needs at least one set"
        degrees = {s.sh_degree for s in sets}
        assert len(degrees) == 1, f"SH degrees differ: {sorted(degrees)}"
        keys = list(sets[0].params)
        assert all(list(s.params) == keys for s in sets), "sets hold different tensors"
        return GaussianSet({k: torch.cat([s.params[k].detach() for s in sets]) for k in keys},
                           torch.cat([s.instance for s in sets]))

    def state_tensors(self) -> dict[str, Tensor]:
        """Every tensor (parameters and the instance column), detached, for checkpoints and hashing."""
        out = {k: v.detach() for k, v in self.params.items()}
        out["instance"] = self.instance
        return out

    @staticmethod
    def from_state_tensors(state: dict[str, Tensor], device: str | torch.device) -> GaussianSet:
        """Inverse of :meth:`state_tensors` (extra per-row tensors a subclass keeps in ``params`` come back too)."""
        params = {k: v.to(device).clone() for k, v in state.items() if k != "instance"}
        return GaussianSet(params, state["instance"].to(device).clone())


def knn_scales(points: np.ndarray, k: int = 3, min_scale: float = 1e-4) -> np.ndarray:
    """Per-point isotropic scale: root-mean-square distance to the ``k`` nearest other points (3DGS init).

    points: [N, 3] -> [N]. Uses scipy's cKDTree; duplicates get ``min_scale``."""
    from scipy.spatial import cKDTree

    assert points.ndim == 2 and points.shape[1] == 3, points.shape
    n = len(points)
    if n < 2:
        return np.full(n, 0.01, np.float64)
    kk = min(k, n - 1)
    dist, _ = cKDTree(points).query(points, k=kk + 1)
    d = dist[:, 1:] if dist.ndim == 2 else dist[:, None]
    return np.maximum(np.sqrt(np.mean(d**2, axis=1)), min_scale)


def init_from_points(points: np.ndarray, colors: np.ndarray, sh_degree: int = 1, *, instance: int = 0,
                     opacity: float | np.ndarray = 0.1, max_scale: np.ndarray | float | None = None, k: int = 3,
                     device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32) -> GaussianSet:
    """Isotropic Gaussians at coloured points, scale from the kNN distance (clipped to ``max_scale``).

    points: [N, 3] world; colors: [N, 3] in [0, 1]; max_scale: scalar or [N] upper bound on the scale."""
    points = np.asarray(points, np.float64)
    colors = np.asarray(colors, np.float64)
    assert points.ndim == 2 and points.shape[1] == 3, points.shape
    assert colors.shape == points.shape, (colors.shape, points.shape)
    n = len(points)
    s = knn_scales(points, k=k)
    if max_scale is not None:
        s = np.minimum(s, max_scale)
    sh = np.zeros((n, num_sh_bases(sh_degree), 3))
    sh[:, 0] = rgb_to_sh0(np.clip(colors, 0.0, 1.0))
    quats = np.zeros((n, 4))
    quats[:, 0] = 1.0
    logit = np.log(opacity / (1.0 - opacity))
    g = GaussianArrays(points, quats, np.repeat(np.log(s)[:, None], 3, axis=1), np.full(n, logit), sh)
    return GaussianSet.from_arrays(g, device=device, dtype=dtype, instance=instance)


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions wxyz ``[N, 4]`` (w >= 0) of rotation matrices ``[N, 3, 3]`` (Shepperd's method)."""
    R = np.asarray(R, np.float64)
    assert R.ndim == 3 and R.shape[1:] == (3, 3), R.shape
    tr = R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2]
    cand = np.stack([tr, R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], -1)
    pick = cand.argmax(-1)
    q = np.empty((len(R), 4))
    for k in range(4):
        sel = pick == k
        r = R[sel]
        if k == 0:
            s = 2 * np.sqrt(1 + tr[sel])
            q[sel] = np.stack([s / 4, (r[:, 2, 1] - r[:, 1, 2]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s,
                               (r[:, 1, 0] - r[:, 0, 1]) / s], -1)
        else:
            i, j, m = k - 1, k % 3, (k + 1) % 3
            s = 2 * np.sqrt(np.maximum(1 + r[:, i, i] - r[:, j, j] - r[:, m, m], 1e-12))
            qq = np.empty((len(r), 4))
            qq[:, 0] = (r[:, m, j] - r[:, j, m]) / s
            qq[:, 1 + i] = s / 4
            qq[:, 1 + j] = (r[:, j, i] + r[:, i, j]) / s
            qq[:, 1 + m] = (r[:, m, i] + r[:, i, m]) / s
            q[sel] = qq
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def init_surfels(points: np.ndarray, colors: np.ndarray, normals: np.ndarray, rays: np.ndarray,
                 footprint: np.ndarray, sh_degree: int = 1, *, instance: int = 0, opacity: float | np.ndarray = 0.1,
                 scale: float = 0.6, thickness: float = 0.1, max_stretch: float = 4.0,
                 device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32) -> GaussianSet:
    """Flat Gaussians lying on the surface each back-projected pixel saw (a splat per pixel, no gaps).

    points, colors [N, 3]; normals [N, 3] world unit normals (rows with |n| < 0.5 fall back to isotropic);
    rays [N, 3] unit viewing directions (camera -> point); footprint [N] pixel size at the point's depth (m).
    In the tangent plane the scale is ``scale * footprint`` across the ray and that divided by |cos| of the
    incidence angle (at most ``max_stretch`` x) along it — the pixel's footprint on an oblique surface; along
    the normal ``thickness`` x the smaller one."""
    points = np.asarray(points, np.float64)
    n = len(points)
    assert colors.shape == points.shape == normals.shape == rays.shape and footprint.shape == (n,), (
        points.shape, colors.shape, normals.shape, rays.shape, footprint.shape)
    nrm = np.asarray(normals, np.float64)
    ok = np.linalg.norm(nrm, axis=-1) > 0.5
    nrm = np.where(ok[:, None], nrm / np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-12), [0, 0, 1.0])
    r = np.asarray(rays, np.float64)
    cos = np.abs((r * nrm).sum(-1))
    e1 = r - (r * nrm).sum(-1, keepdims=True) * nrm
    len1 = np.linalg.norm(e1, axis=-1, keepdims=True)
    alt = np.cross(nrm, np.where(np.abs(nrm[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))  # ray along the normal
    e1 = np.where(len1 > 1e-6, e1 / np.maximum(len1, 1e-12), alt / np.linalg.norm(alt, axis=-1, keepdims=True))
    e2 = np.cross(nrm, e1)
    R = np.stack([e1, e2, nrm], axis=-1)  # columns: the Gaussian's axes in world coordinates
    s_across = scale * np.asarray(footprint, np.float64)
    s_along = s_across / np.clip(cos, 1.0 / max_stretch, 1.0)
    log_s = np.log(np.maximum(np.stack([s_along, s_across, thickness * s_across], -1), 1e-6))
    iso = np.log(np.maximum(s_across, 1e-6))
    log_s[~ok] = iso[~ok, None]
    sh = np.zeros((n, num_sh_bases(sh_degree), 3))
    sh[:, 0] = rgb_to_sh0(np.clip(np.asarray(colors, np.float64), 0.0, 1.0))
    quats = rotmat_to_quat(R)
    quats[~ok] = [1.0, 0, 0, 0]
    logit = np.log(opacity / (1.0 - opacity))
    g = GaussianArrays(points, quats, log_s, np.full(n, logit), sh)
    return GaussianSet.from_arrays(g, device=device, dtype=dtype, instance=instance)
