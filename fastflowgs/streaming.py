"""The shared streaming base: scene layers, the cached t = 0 initialisation and the per-frame loop.

``GaussianStreamingMethod`` implements ``monaco4d.methods.StreamingMethod``. 3DGS-Base
(``baselines.base3dgs.Base3DGS``) is this class unchanged; FastFlowGS (``fastflowgs.method``) overrides
:meth:`GaussianStreamingMethod.predict`. Per frame t > 0 (:meth:`step`)::

    stats = self.predict(t)          # hook: move / clone / split dynamic Gaussians (base: nothing)
    diagnostics                      # share of dynamic Gaussians inside the train masks at t
    dynamic finetune, iters steps    # foreground-masked 0.8 L1 + 0.2 (1 - SSIM), all dynamic parameters,
                                     # rendered over crop windows around the dynamic layer, composited
                                     # against cached static renders with a depth test
    static SH-only update            # every static_sh_every frames: sh0/shN of static Gaussians + skybox

The scene: ``self.static`` (GaussianSet, instance 0), ``self.dynamic`` (one GaussianSet holding every
instance's Gaussians, the ``instance`` column names the car; rows of one instance are
``self.instance_rows(i)``), ``self.sky`` (Skybox). Design and figures: docs/methods.md.
"""

from __future__ import annotations

import io
import math
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from fastflowgs.gaussians.model import PARAM_NAMES, GaussianSet, init_from_points, init_surfels
from fastflowgs.gaussians.ply import save_ply
from fastflowgs.optim.adam import DEFAULT_LRS, GaussianOptimizer, exponential_lr
from fastflowgs.optim.densify import DensifyStrategy, clone_gaussians, split_gaussians
from fastflowgs.optim.losses import depth_loss, photometric_loss, psnr
from fastflowgs.render import RenderOutput
from fastflowgs.scene.init import (
    ContentHasher,
    backproject,
    cache_path,
    default_cache_dir,
    fineness_ratio,
    finest_observations,
    load_cache,
    save_cache,
    subsample,
)
from fastflowgs.scene.layers import (
    Window,
    bbox_of_mask,
    camera_tensors,
    common_windows,
    composite_layers,
    layer_depth,
    ray_directions,
    render_layer,
    union_bbox,
)
from fastflowgs.scene.skybox import Skybox
from monaco4d.atomic import atomic_write_bytes
from monaco4d.errors import Monaco4DError

SKY_ID = 65535
STATE_FORMAT = "fastflowgs-streaming-state-v1"

DEFAULT_CONFIG: dict = {
    "iters": 100,  # dynamic finetune iterations per frame t > 0
    "init_cache": None,  # directory of the t = 0 cache (None: default_cache_dir(); False / "off": no cache)
    "seed": 0,
    "sh_degree": 1,
    # static layer (t = 0)
    "static_stride": 2,  # back-project every n-th pixel
    # 80k beat 25k / 40k by 0.3 / 0.05 dB of test-view PSNR at t = 0 (tiny seeds 907, 5150, 311, with init views)
    "static_max_points": 80_000,
    "static_max_depth": 1500.0,  # m; farther surfaces are left to the skybox
    "static_init_iters": 150,
    # views per iteration of the static fit at t = 0; 4 beat 2 by 0.10 dB (seeds 907, 5150, 311)
    # and 0.14 dB (4242, 777) of test-view PSNR at t = 0; 300 iterations of 4 views overfit (-0.2 dB)
    "static_batch": 4,
    # back-project the init (hemisphere) views' static pixels too: +0.5 dB of test-view PSNR at t = 0 on tiny
    # (seeds 907, 5150, 311; +0.7 dB on 4242, 777, which the choice did not see)
    "static_from_init": True,
    "static_finest": True,  # drop points seen >= 2x finer by another view (scene.init.finest_observations)
    "static_surfels": True,  # flat Gaussians oriented by the views' normals (False: isotropic, kNN-clipped)
    # initial opacity and scale (this x the back-projected pixel footprint x stride): fainter, wider surfels blend
    # where the views disagree; 0.3 / 0.6 beat 0.6 / 0.45 by 0.23 dB on seeds 907, 5150, 311 and 0.20 dB on 4242, 777
    "static_opacity": 0.3,
    "static_scale": 0.6,
    # where finer observations of the same surface exist, they dominate the blend: a surfel starts at static_opacity x
    # (its footprint / the finest footprint among its 64 nearest within 5 footprints) ^ -static_fine_weight; 1.5 beat
    # uniform opacity by +0.15 dB (seeds 907, 5150) and +0.12 to +0.22 dB (311, 4242, 777, 8123: unseen by the choice)
    "static_fine_weight": 1.5,
    "static_lr_scale": 0.1,  # means lr = 1.6e-4 * static_lr_scale (m): depth-initialised points barely move
    # weight of the depth term of the static fit at t = 0: mean |D - D_view| / D_view (clipped at 1) over the static
    # pixels the layer covers, D the layer's expected depth, D_view the train / init view's depth (the range sensor
    # the static layer is built from); 1.0 beat 0 by +0.37 dB of test-view PSNR at t = 0 (tiny seeds 907, 5150, where
    # 0.5 / 2 gave +0.34 / +0.27), +0.38 dB on 311, 4242, 777, 8123 and +0.62 dB on 2718, 1618 (unseen by the choice)
    "static_depth_weight": 1.0,
    # dynamic layer (t = 0)
    "dynamic_stride": 1,
    "dynamic_max_points": 1_200,  # per instance
    "dynamic_init_iters": 150,
    "dynamic_batch": 4,  # init (hemisphere) views per iteration
    "dynamic_opacity": 0.5,
    "alpha_weight": 0.3,  # hemisphere fit: L1 between the layer's alpha and the instance mask
    "init_frame_iters": 50,  # then the per-frame finetune on the train views at t = 0
    # regularisation / densification
    "scale_reg": 0.01,  # weight of the anisotropy penalty relu(log(max/min scale) - log(max_aniso))
    "max_aniso": 8.0,
    "densify_every": 50,  # refinement period (iterations) of the dynamic fits; 0 = no densification
    "grow_grad2d": 2e-4,
    "max_dynamic": 3_000,
    # per frame
    "means_lr_final": 0.1,  # per-frame means lr decays to this fraction over the frame's iterations
    "static_sh_every": 4,  # frames between static SH-only updates (0 = never)
    "static_sh_iters": 5,
    "static_sh_batch": 2,  # full train views per SH-only step (4 made demo's update frame 5.0 -> 8.5 s)
    "psnr_threshold": None,  # dB: log the finetune iterations / seconds until the train-view PSNR first reaches it
    "crop_margin": 6,  # px around the dynamic layer's screen box
    "views_per_iter": 4,  # train views rendered per finetune iteration (random subset when more; 0 = all)
    "bucket_ratio": 2.0,  # views whose crop boxes differ more than this in area go to different size buckets (0: one)
    "crop": True,  # False: the dynamic layer is rendered over the full train views (the reference for the benchmark)
    "sky_size": [16, 32],  # skybox texture rows, columns (equirectangular)
    "sky_lr": 0.05,
}
# Config keys that shape the t = 0 state (and so its cache key); everything else may differ between methods.
INIT_KEYS = ("seed", "sh_degree", "static_stride", "static_max_points", "static_max_depth", "static_init_iters",
             "static_batch", "static_opacity", "static_fine_weight", "static_depth_weight",
             "static_from_init", "static_finest", "static_surfels", "static_scale",
             "static_lr_scale",
             "dynamic_stride",
             "dynamic_max_points",
             "dynamic_init_iters", "dynamic_batch", "dynamic_opacity", "alpha_weight", "init_frame_iters",
             "scale_reg", "max_aniso", "densify_every", "grow_grad2d", "max_dynamic", "means_lr_final",
             "crop_margin", "crop", "views_per_iter", "bucket_ratio", "sky_size", "sky_lr")


class MethodConfigError(Monaco4DError):
    """A bad method configuration value."""


def _instance_ids(data) -> list[int]:
    out = []
    for inst in data.instances:
        out.append(int(inst.id if hasattr(inst, "id") else inst["id"] if isinstance(inst, dict) else inst))
    return out


class _Timer:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def __call__(self, stage: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - t0


class GaussianStreamingMethod:
    """Streaming 3-layer Gaussian reconstruction; subclasses override :meth:`predict` (see module docstring)."""

    name = "gaussian-streaming"
    display_name = "Gaussian streaming base"
    description = "static / per-instance dynamic / skybox layers, per-frame masked L1+SSIM finetune"
    required_layers: tuple[str, ...] = ("rgb", "mask", "depth")
    oracle: str | None = None

    @classmethod
    def default_config(cls) -> dict:
        return {k: (list(v) if isinstance(v, list) else v) for k, v in DEFAULT_CONFIG.items()}

    def __init__(self, config: dict | None = None, device: str = "cpu"):
        cfg = self.default_config()
        cfg.update(config or {})
        self.config = cfg
        for key in ("iters", "static_init_iters", "dynamic_init_iters", "init_frame_iters", "static_sh_iters"):
            if not isinstance(cfg[key], int) or isinstance(cfg[key], bool) or cfg[key] < 0:
                raise MethodConfigError(f"config {key!r} must be a non-negative integer, got {cfg[key]!r}")
        for key in ("static_batch", "static_sh_batch"):
            if not isinstance(cfg[key], int) or isinstance(cfg[key], bool) or cfg[key] < 1:
                raise MethodConfigError(f"config {key!r} must be a positive integer, got {cfg[key]!r}")
        vpi, ratio = cfg["views_per_iter"], cfg["bucket_ratio"]
        if not isinstance(vpi, int) or isinstance(vpi, bool) or vpi < 0:
            raise MethodConfigError(f"config 'views_per_iter' must be a non-negative integer, got {vpi!r}")
        if not isinstance(ratio, int | float) or isinstance(ratio, bool) or not (ratio == 0 or ratio >= 1):
            raise MethodConfigError(f"config 'bucket_ratio' must be 0 (one bucket) or >= 1, got {ratio!r}")
        for key in ("static_fine_weight", "static_depth_weight"):
            w = cfg[key]
            if not isinstance(w, int | float) or isinstance(w, bool) or not (math.isfinite(w) and w >= 0):
                raise MethodConfigError(f"config {key!r} must be a number >= 0, got {w!r}")
        if not isinstance(cfg["sh_degree"], int) or not 0 <= cfg["sh_degree"] <= 3:
            raise MethodConfigError(f"config 'sh_degree' must be 0..3, got {cfg['sh_degree']!r}")
        dev = torch.device(device)
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise MethodConfigError(f"device {device!r}: CUDA is not available on this machine")
        self.device = dev
        self.dtype = torch.float32
        self.gen = torch.Generator().manual_seed(int(cfg["seed"]))
        self.data = None
        self.t = -1
        self.static = GaussianSet.empty(cfg["sh_degree"], dev)
        self.dynamic = GaussianSet.empty(cfg["sh_degree"], dev)
        self.sky = Skybox(*cfg["sky_size"], device=dev)
        self.instances: list[int] = []
        self.dyn_opt: GaussianOptimizer | None = None
        self.static_opt: GaussianOptimizer | None = None
        self.sky_opt: torch.optim.Adam | None = None
        self.densify_counts = {"cloned": 0, "split": 0, "pruned": 0}
        self.init_info: dict = {}
        self._static_cache: dict = {}
        self._images: dict = {}

    # ================================================================== protocol
    def initialize(self, data) -> dict:
        """t = 0: the three layers from frame 0 (cached on disk, see :mod:`fastflowgs.scene.init`)."""
        timer = _Timer()
        self.data = data
        self.instances = _instance_ids(data)
        self._static_cache.clear()
        self._images.clear()
        with timer("init_key"):
            key, path = self._init_cache_location()
        state = None
        if path is not None:
            state = load_cache(path)
        if state is not None:
            self._load_scene(state)
            self.init_info = {"cache": "hit", "path": str(path), "key": key}
        else:
            with timer("init_static"):
                self._init_static()
            with timer("init_dynamic"):
                self._init_dynamic()
            with timer("init_frame"):
                self._new_dynamic_optimizer()
                self._finetune(0, self.config["init_frame_iters"])
            if path is not None:
                save_cache(path, self._scene_state())
            self.init_info = {"cache": "miss" if path is not None else "off", "path": str(path), "key": key}
        # the frame loop starts from the same state and RNG whether or not the cache hit
        self.gen = torch.Generator().manual_seed(int(self.config["seed"]) + 1)
        self._new_dynamic_optimizer()
        self._new_static_optimizer()
        self._static_cache.clear()
        self.t = 0
        with timer("eval"):
            ev = self._evaluate_train(0)
        return self._stats(ev, timer, iterations=0, init_cache=self.init_info["cache"])

    def predict(self, t: int) -> dict:
        """Hook run first in :meth:`step`: move / clone / split dynamic Gaussians toward frame t.

        The base predicts nothing (3DGS-Base); subclasses return their own stats (merged into step's)."""
        return {}

    def step(self, t: int) -> dict:
        """Frame t > 0: predict, diagnostics, dynamic finetune, static SH-only update; returns per-frame stats."""
        if self.data is None:
            raise RuntimeError("initialize(data) must run before step(t)")
        if t <= self.t:
            raise ValueError(f"step({t}) after frame {self.t}: frames must increase")
        timer = _Timer()
        with timer("predict"):
            extra = self.predict(t) or {}
        with timer("diagnostics"):
            overlap = self.mask_overlap(t)
        with timer("finetune"):
            ev = self._finetune(t, self.config["iters"])
        every = self.config["static_sh_every"]
        if every and t % every == 0 and self.config["static_sh_iters"]:
            with timer("static_sh"):
                self._update_static_sh(t, self.config["static_sh_iters"])
        self.t = t
        self._forget_images(t)
        stats = self._stats(ev, timer, iterations=self.config["iters"], mask_overlap=overlap,
                            **{k: ev[k] for k in ("iters_to_threshold", "seconds_to_threshold") if k in ev})
        for k, v in extra.items():
            stats.setdefault(k, v)
        return stats

    @torch.no_grad()
    def render(self, camera, t: int) -> np.ndarray:
        """uint8 ``[H, W, 3]`` composite of the three layers seen by ``camera`` (any split) at frame t."""
        st = self._static_view(camera, t)
        vm, ks = camera_tensors([camera], [t], None, self.device, self.dtype)
        out = render_layer(self.dynamic, vm, ks, camera.width, camera.height, render_depth=True)
        img = composite_layers(out.colors, out.alphas, layer_depth(out), st["color"][None], st["alpha"][None],
                               st["depth"][None], st["sky"][None])[0]
        return (img.clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()

    # ================================================================== what subclasses use
    def train_cameras(self, t: int | None = None) -> list:
        """Train cameras (those existing at t when given)."""
        cams = self.data.cameras(split="train")
        return [c for c in cams if t is None or c.exists_at(t)]

    def image(self, cam, t: int) -> Tensor:
        """Train / init view colour as float ``[H, W, 3]`` in [0, 1] on the method's device (memoised per frame)."""
        key = ("rgb", cam.id, t)
        if key not in self._images:
            rgb = self.data.rgb(cam, t)
            self._images[key] = torch.as_tensor(rgb, device=self.device).to(self.dtype) / 255.0
        return self._images[key]

    def depth(self, cam, t: int) -> Tensor:
        """Train / init view z-depth (m) as float ``[H, W]`` on the method's device, +inf where no surface
        (memoised per frame)."""
        key = ("depth", cam.id, t)
        if key not in self._images:
            d = np.asarray(self.data.depth(cam, t))
            self._images[key] = torch.as_tensor(d, device=self.device).to(self.dtype)
        return self._images[key]

    def mask(self, cam, t: int) -> np.ndarray:
        """Instance mask uint16 ``[H, W]`` of a train / init view (memoised per frame)."""
        key = ("mask", cam.id, t)
        if key not in self._images:
            self._images[key] = np.asarray(self.data.mask(cam, t))
        return self._images[key]

    def foreground(self, cam, t: int) -> np.ndarray:
        """bool ``[H, W]``: pixels of any instance."""
        m = self.mask(cam, t)
        return (m > 0) & (m < SKY_ID)

    @property
    def dynamic_instance(self) -> Tensor:
        """``[N]`` int32 instance id of every dynamic Gaussian."""
        return self.dynamic.instance

    def instance_rows(self, instance: int) -> Tensor:
        """int64 row indices of one instance's dynamic Gaussians."""
        return torch.nonzero(self.dynamic.instance == int(instance)).squeeze(1)

    def dynamic_means(self) -> Tensor:
        """Detached ``[N, 3]`` means of the dynamic layer (all instances)."""
        return self.dynamic.params["means"].detach()

    def set_dynamic_means(self, means: Tensor, rows: Tensor | None = None, reset_state: bool = False) -> None:
        """Move dynamic Gaussians: ``means [M, 3]`` for ``rows [M]`` (default all); Adam moments kept or zeroed."""
        if rows is None:
            rows = torch.arange(len(self.dynamic), device=self.device)
        assert means.shape == (len(rows), 3), (means.shape, len(rows))
        self.dyn_opt.replace_rows(rows, {"means": means.to(self.device, self.dtype)}, reset_state=reset_state)
        self.dynamic = self.dyn_opt.gs

    def clone_dynamic(self, rows: Tensor) -> None:
        """Duplicate dynamic rows (appended at the end; Adam moments copied)."""
        clone_gaussians(self.dyn_opt, rows.to(self.device))
        self.dynamic = self.dyn_opt.gs

    def split_dynamic(self, rows: Tensor, factor: float = 1.6) -> None:
        """Replace dynamic rows by two smaller samples each (appended at the end; fresh Adam moments)."""
        split_gaussians(self.dyn_opt, rows.to(self.device), generator=self.gen, factor=factor)
        self.dynamic = self.dyn_opt.gs

    def keep_dynamic(self, keep: Tensor) -> None:
        """Prune: keep the dynamic rows where ``keep [N]`` is True."""
        self.dyn_opt.keep(keep.to(self.device))
        self.dynamic = self.dyn_opt.gs

    def render_train_views(self, t: int, top_k: int = 0, cams: list | None = None) -> RenderOutput:
        """The dynamic layer alone, rendered into the train views (poses of frame t), full size, with top-K ids.

        ``topk_ids`` index the rows of ``self.dynamic`` (all instances concatenated). Every view must have the
        same size (pass ``cams`` to choose a subset). No gradient."""
        cams = self.train_cameras(t) if cams is None else cams
        sizes = {c.size for c in cams}
        if len(sizes) != 1:
            raise ValueError(f"render_train_views needs views of one size, got {sorted(sizes)}; pass cams=")
        (w, h), = sizes
        vm, ks = camera_tensors(cams, [t] * len(cams), None, self.device, self.dtype)
        with torch.no_grad():
            return render_layer(self.dynamic, vm, ks, w, h, top_k=top_k)

    def static_view(self, cam, t: int) -> dict[str, Tensor]:
        """Cached static render of a view: color [H, W, 3], alpha [H, W, 1], depth [H, W, 1] (+inf empty), sky."""
        return self._static_view(cam, t)

    @torch.no_grad()
    def mask_overlap(self, t: int) -> float:
        """Share of (dynamic Gaussian, train view) pairs, centre in the image at t, whose centre pixel shows its own
        instance in the mask at t (3DGS-Base's failure mode: falls as Gaussians are left behind). NaN if none."""
        if len(self.dynamic) == 0:
            return float("nan")
        pts = self.dynamic_means().cpu().numpy().astype(np.float64)
        inst = self.dynamic.instance.cpu().numpy()
        inside = total = 0
        for cam in self.train_cameras(t):
            uv, z = cam.project(pts, t)
            u, v = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
            ok = (z > 0) & (u >= 0) & (v >= 0) & (u < cam.width) & (v < cam.height)
            if not ok.any():
                continue
            m = self.mask(cam, t)
            inside += int((m[v[ok], u[ok]] == inst[ok]).sum())
            total += int(ok.sum())
        return inside / total if total else float("nan")

    # ================================================================== checkpoints and export
    def save_state(self, directory: Path) -> None:
        """Everything :meth:`step` depends on (layers, optimisers, RNG, frame) in ``directory/state.pt``."""
        state = {
            "format": STATE_FORMAT, "t": self.t, "scene": self._scene_state(),
            "dyn_opt": self.dyn_opt.state_dict(), "static_opt": self.static_opt.state_dict(),
            "sky_opt": self.sky_opt.state_dict(), "gen": self.gen.get_state(),
            "densify_counts": dict(self.densify_counts), "extra": self._extra_state(),
        }  # fmt: skip
        buf = io.BytesIO()
        torch.save(state, buf)
        Path(directory).mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(Path(directory) / "state.pt", buf.getvalue())

    def load_state(self, directory: Path) -> None:
        path = Path(directory) / "state.pt"
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except (OSError, RuntimeError, EOFError) as err:
            raise Monaco4DError(f"{path}: unreadable checkpoint ({err})") from None
        if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
            raise Monaco4DError(f"{path}: not a {STATE_FORMAT} checkpoint")
        self._load_scene(state["scene"])
        self._new_dynamic_optimizer()
        self._new_static_optimizer()
        self.dyn_opt.load_state_dict(state["dyn_opt"])
        self.static_opt.load_state_dict(state["static_opt"])
        self.sky_opt.load_state_dict(state["sky_opt"])
        self.gen.set_state(state["gen"])
        self.densify_counts = dict(state["densify_counts"])
        self._load_extra_state(state.get("extra", {}))
        self.t = int(state["t"])
        self._static_cache.clear()

    def _extra_state(self) -> dict:
        """Subclass hook: more tensors / plain values for the checkpoint."""
        return {}

    def _load_extra_state(self, extra: dict) -> None:
        """Subclass hook: restore what :meth:`_extra_state` saved."""

    def export_ply(self, directory: Path, t: int) -> list[Path]:
        """``static.ply`` and ``dynamic.ply`` (3DGS layout, ``instance`` column) of the current model."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        return [save_ply(directory / "static.ply", self.static.to_arrays()),
                save_ply(directory / "dynamic.ply", self.dynamic.to_arrays())]

    # ================================================================== t = 0
    def init_cache_key(self, data) -> str:
        """SHA-256 of the init config (:data:`INIT_KEYS`), the sequence id, and the cameras and decoded rgb / depth /
        mask images at t = 0 that the initialisation reads (train and init cameras)."""
        hasher = ContentHasher({k: self.config[k] for k in INIT_KEYS} | {"sequence": data.id})
        cams = [c for c in data.cameras(split="train") if c.exists_at(0)]
        cams += [c for c in data.cameras(split="init") if c.exists_at(0)]
        for cam in cams:
            hasher.add_camera(cam, 0)
            for layer in ("rgb", "depth", "mask"):
                hasher.add_array(f"{layer}:{cam.id}", np.asarray(getattr(data, layer)(cam, 0)))
        return hasher.hexdigest()

    def _init_cache_location(self) -> tuple[str, Path | None]:
        setting = self.config.get("init_cache")
        key = self.init_cache_key(self.data)
        if setting is False or (isinstance(setting, str) and setting.lower() in ("off", "none", "")):
            return key, None
        base = default_cache_dir() if setting in (None, True) else Path(setting)
        return key, cache_path(base, self.data.id, key)

    def _view_normals(self, cams: list) -> list[np.ndarray] | None:
        """The views' normals at t = 0 (train, and init with static_from_init), or None when any cannot be read (the
        surfels then fall back to isotropic Gaussians)."""
        try:
            return [np.asarray(self.data.normals(cam, 0)) for cam in cams]
        except (Monaco4DError, OSError):
            return None

    def _init_cameras(self) -> list:
        return [c for c in self.data.cameras(split="init") if c.exists_at(0)]

    def _init_static(self) -> None:
        cfg = self.config
        rng = np.random.default_rng(int(cfg["seed"]))
        cams = self.train_cameras(0)
        if not cams:
            raise Monaco4DError(f"{self.data.id}: no train camera exists at frame 0")
        if cfg["static_from_init"]:
            cams = cams + self._init_cameras()
        normals = self._view_normals(cams) if cfg["static_surfels"] else None
        surfels = normals is not None
        parts = []
        for i, cam in enumerate(cams):
            m = self.mask(cam, 0)
            parts.append(backproject(cam, 0, self.data.rgb(cam, 0), self.depth(cam, 0).cpu().numpy(), m == 0,
                                     stride=cfg["static_stride"], max_depth=cfg["static_max_depth"],
                                     normals=normals[i] if surfels else None))
        p, c, f, *nr = (np.concatenate(x) for x in zip(*parts, strict=True))
        if cfg["static_finest"]:
            fine = finest_observations(p, f)
            p, c, f, nr = p[fine], c[fine], f[fine], [x[fine] for x in nr]
        keep = subsample(len(p), cfg["static_max_points"], rng)
        opacity = cfg["static_opacity"]
        if cfg["static_fine_weight"]:
            ratio = fineness_ratio(p[keep], f[keep])
            opacity = np.clip(opacity * ratio ** -float(cfg["static_fine_weight"]), 0.02, 0.9)
        if surfels:  # flat splats on the surface each pixel saw (normals of the train views)
            self.static = init_surfels(p[keep], c[keep], nr[0][keep], nr[1][keep], f[keep], cfg["sh_degree"],
                                       instance=0, opacity=opacity, scale=cfg["static_scale"],
                                       device=self.device, dtype=self.dtype)
        else:
            self.static = init_from_points(p[keep], c[keep], cfg["sh_degree"], instance=0,
                                           opacity=opacity, max_scale=f[keep] * cfg["static_scale"],
                                           device=self.device, dtype=self.dtype)
        sky_px = [self.image(cam, 0)[torch.as_tensor(self.mask(cam, 0) == SKY_ID, device=self.device)]
                  for cam in cams]
        sky_px = torch.cat(sky_px)
        color = sky_px.mean(0).tolist() if len(sky_px) else (0.6, 0.7, 0.9)
        self.sky = Skybox(*cfg["sky_size"], color=color, device=self.device, dtype=self.dtype)
        iters = cfg["static_init_iters"]
        if iters == 0 or len(self.static) == 0:
            return
        lrs = dict(DEFAULT_LRS)
        lrs["means"] = DEFAULT_LRS["means"] * cfg["static_lr_scale"]
        opt = GaussianOptimizer(self.static, lrs)
        sky_opt = torch.optim.Adam([self.sky.logits.requires_grad_(True)], lr=cfg["sky_lr"])
        groups = self._size_groups(cams)
        for it in range(iters):
            loss = self._static_loss(self._static_views(groups, it, cfg["static_batch"]), 0,
                                     depth_weight=float(cfg["static_depth_weight"]))
            opt.zero_grad()
            sky_opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step(it)
            sky_opt.step()
        self.static = opt.gs
        self.sky.logits = self.sky.logits.detach()
        self.static.requires_grad_(False)

    def _static_loss(self, views: list, t: int, depth_weight: float = 0.0) -> Tensor:
        """Photometric loss of static + sky on the non-instance pixels of full views (dynamic layer composited,
        detached) — the objective of the static fit at t = 0 (with ``depth_weight`` x the depth term) and of the
        SH-only updates."""
        w, h = views[0].size
        vm, ks = camera_tensors(views, [t] * len(views), None, self.device, self.dtype)
        st = render_layer(self.static, vm, ks, w, h)
        sky = self.sky.lookup(torch.stack([ray_directions(c, t, None, self.device, self.dtype) for c in views]))
        with torch.no_grad():
            dy = render_layer(self.dynamic, vm, ks, w, h)
        comp = composite_layers(dy.colors, dy.alphas, layer_depth(dy), st.colors, st.alphas, layer_depth(st), sky)
        gt = torch.stack([self.image(c, t) for c in views])
        bg = torch.as_tensor(np.stack([~self.foreground(c, t) for c in views]), device=self.device)
        loss = photometric_loss(comp, gt, bg)
        if depth_weight:
            d_view = torch.stack([self.depth(c, t) for c in views])
            loss = loss + depth_weight * depth_loss(st.depths[..., 0], st.alphas[..., 0].detach(), d_view,
                                                    bg & (d_view < self.config["static_max_depth"]))
        return loss

    def _init_dynamic(self) -> None:
        cfg = self.config
        rng = np.random.default_rng(int(cfg["seed"]) + 17)
        cams = self._init_cameras()
        sets = []
        for inst in self.instances:
            pts, cols, foot = [], [], []
            for cam in cams:
                m = self.mask(cam, 0)
                if not (m == inst).any():
                    continue
                p, c, f = backproject(cam, 0, self.data.rgb(cam, 0), self.depth(cam, 0).cpu().numpy(), m == inst,
                                      stride=cfg["dynamic_stride"])
                pts.append(p), cols.append(c), foot.append(f)
            if not pts:
                continue
            p, c, f = np.concatenate(pts), np.concatenate(cols), np.concatenate(foot)
            keep = subsample(len(p), cfg["dynamic_max_points"], rng)
            sets.append(init_from_points(p[keep], c[keep], cfg["sh_degree"], instance=inst,
                                         opacity=cfg["dynamic_opacity"], max_scale=f[keep] * 0.6,
                                         device=self.device, dtype=self.dtype))
        self.dynamic = GaussianSet.cat(sets) if sets else GaussianSet.empty(cfg["sh_degree"], self.device)
        iters = cfg["dynamic_init_iters"]
        views = [c for c in cams if self.foreground(c, 0).any()]
        if iters == 0 or len(self.dynamic) == 0 or not views:
            return
        opt = GaussianOptimizer(self.dynamic, self._dynamic_lrs())
        strategy = self._strategy(iters)
        groups = self._size_groups(views)
        for it in range(iters):
            group = groups[it % len(groups)]
            pick = torch.randperm(len(group), generator=self.gen)[: cfg["dynamic_batch"]].tolist()
            batch = [group[i] for i in pick]
            w, h = batch[0].size
            vm, ks = camera_tensors(batch, [0] * len(batch), None, self.device, self.dtype)
            out = render_layer(opt.gs, vm, ks, w, h, render_depth=False)
            strategy.step_pre_backward(out)
            gt = torch.stack([self.image(c, 0) for c in batch])
            fg = torch.as_tensor(np.stack([self.foreground(c, 0) for c in batch]), device=self.device)
            loss = photometric_loss(out.colors, gt * fg[..., None], fg)
            loss = loss + cfg["alpha_weight"] * (out.alphas[..., 0] - fg.to(self.dtype)).abs().mean()
            loss = loss + self._scale_penalty(opt.gs)
            opt.zero_grad()
            loss.backward()
            self._count(strategy.step_post_backward(opt, out, it, w, h, generator=self.gen))
            opt.step(it)
        self.dynamic = opt.gs

    # ================================================================== per frame
    def _dynamic_lrs(self) -> dict[str, float]:
        lrs = dict(DEFAULT_LRS)
        lrs["means"] = DEFAULT_LRS["means"] * self._dynamic_extent()
        return lrs

    def _dynamic_extent(self) -> float:
        """Size of the dynamic layer: the largest per-instance bounding-box diagonal (m), at least 1."""
        ext = 1.0
        for inst in self.instances:
            rows = self.instance_rows(inst)
            if len(rows) > 1:
                p = self.dynamic.params["means"].detach()[rows]
                ext = max(ext, float((p.max(0).values - p.min(0).values).norm()))
        return ext

    def _strategy(self, iters: int) -> DensifyStrategy:
        every = self.config["densify_every"]
        return DensifyStrategy(scene_scale=self._dynamic_extent(), refine_start=every if every else iters + 1,
                               refine_every=max(every, 1), refine_stop=iters if every else 0,
                               grow_grad2d=self.config["grow_grad2d"], max_gaussians=self.config["max_dynamic"])

    def _count(self, changes: dict) -> None:
        for k, v in changes.items():
            self.densify_counts[k] = self.densify_counts.get(k, 0) + v

    def _scale_penalty(self, gs: GaussianSet) -> Tensor:
        w = self.config["scale_reg"]
        if not w or len(gs) == 0:
            return torch.zeros((), device=self.device)
        ls = gs.params["log_scales"]
        return w * torch.relu(ls.max(-1).values - ls.min(-1).values - math.log(self.config["max_aniso"])).mean()

    def _new_dynamic_optimizer(self) -> None:
        self.dyn_opt = GaussianOptimizer(self.dynamic, self._dynamic_lrs())
        self.dynamic = self.dyn_opt.gs

    def _new_static_optimizer(self) -> None:
        self.static_opt = GaussianOptimizer(self.static, {"sh0": DEFAULT_LRS["sh0"], "shN": DEFAULT_LRS["shN"]})
        self.static = self.static_opt.gs
        self.sky.logits = self.sky.logits.detach().requires_grad_(True)
        self.sky_opt = torch.optim.Adam([self.sky.logits], lr=self.config["sky_lr"])

    def _size_groups(self, cams: list) -> list[list]:
        groups: dict[tuple[int, int], list] = {}
        for c in cams:
            groups.setdefault(c.size, []).append(c)
        return [groups[k] for k in sorted(groups)]

    def _crop_windows(self, cams: list, t: int) -> tuple[list, list[tuple[int, int, int, int]]]:
        """Views where the dynamic layer or a foreground mask appears at t and per view the box (x0, y0, x1, y1)
        covering the foreground mask and the dynamic Gaussians' screen footprint (3-sigma); full views with
        ``crop`` off."""
        pts = self.dynamic_means().cpu().numpy().astype(np.float64)
        r3 = 3 * self.dynamic.scales().detach().max(-1).values.cpu().numpy().astype(np.float64)
        boxes, keep = [], []
        for cam in cams:
            box = bbox_of_mask(self.foreground(cam, t))
            if len(pts):
                uv, z = cam.project(pts, t)
                vis = z > 1e-2
                rad = r3[vis] * float(cam.K(t)[0, 0]) / z[vis] + 1
                u, v = uv[vis, 0], uv[vis, 1]
                on = (u + rad > 0) & (u - rad < cam.width) & (v + rad > 0) & (v - rad < cam.height)
                if on.any():
                    x0 = int(np.clip(np.floor((u - rad)[on].min()), 0, cam.width))
                    y0 = int(np.clip(np.floor((v - rad)[on].min()), 0, cam.height))
                    x1 = int(np.clip(np.ceil((u + rad)[on].max()), 0, cam.width))
                    y1 = int(np.clip(np.ceil((v + rad)[on].max()), 0, cam.height))
                    if x1 > x0 and y1 > y0:
                        box = union_bbox(box, (x0, y0, x1, y1))
            if box is not None:
                boxes.append(box)
                keep.append(cam)
        if not keep:
            return [], []
        if not self.config["crop"]:
            boxes = [(0, 0, c.width, c.height) for c in keep]
        return keep, boxes

    def _crop_batch(self, t: int) -> list[dict] | None:
        """The train views at t cropped to windows, in size buckets, or None when the dynamic layer is nowhere.

        Views are sorted by box area and cut into buckets whose areas differ at most ``bucket_ratio``x (a bucket
        holds at least ``views_per_iter`` views); the views of a bucket share one window size, so one batched
        render serves any subset of them, and small cars are not rendered at the size of the biggest (onboard
        views the car fills beside trackside views where it is a few pixels). Each bucket: ``cams``, ``vm``
        [C,4,4], ``ks`` [C,3,3], ``w``, ``h``, ``gt`` [C,h,w,3], ``fg`` [C,h,w] bool, ``static`` (color, alpha,
        depth, sky)."""
        cams, boxes = self._crop_windows(self.train_cameras(t), t)
        if not cams:
            return None
        area = [(b[2] - b[0]) * (b[3] - b[1]) for b in boxes]
        order = sorted(range(len(cams)), key=lambda i: -area[i])
        per_iter, ratio = self.config["views_per_iter"], float(self.config["bucket_ratio"])
        buckets: list[list[int]] = [[]]
        for i in order:
            b = buckets[-1]
            # views_per_iter 0 means every view every iteration: one bucket, as does bucket_ratio 0
            if b and per_iter and len(b) >= per_iter and ratio > 0 and area[i] * ratio < area[b[0]]:
                buckets.append([])
            buckets[-1].append(i)
        margin = self.config["crop_margin"] if self.config["crop"] else 0
        groups = []
        for idx in buckets:
            bc = [cams[i] for i in idx]
            wins = common_windows([boxes[i] for i in idx], [c.width for c in bc], [c.height for c in bc],
                                  margin=margin)
            vm, ks = camera_tensors(bc, [t] * len(bc), wins, self.device, self.dtype)
            pairs = list(zip(bc, wins, strict=True))
            gt = torch.stack([win.slice(self.image(c, t)) for c, win in pairs])
            fg = torch.as_tensor(np.stack([win.slice(self.foreground(c, t)[..., None])[..., 0] for c, win in pairs]),
                                 device=self.device)
            st = [self._static_window(c, t, win) for c, win in pairs]
            static = tuple(torch.stack([x[k] for x in st]) for k in ("color", "alpha", "depth", "sky"))
            groups.append({"cams": bc, "vm": vm, "ks": ks, "w": wins[0].w, "h": wins[0].h, "gt": gt, "fg": fg,
                           "static": static})
        return groups

    @staticmethod
    def _render_group(gs: GaussianSet, g: dict, rows: Tensor | slice = slice(None)):
        """(RenderOutput, composite [c,h,w,3]) of the views ``rows`` of one bucket."""
        out = render_layer(gs, g["vm"][rows], g["ks"][rows], g["w"], g["h"])
        st_c, st_a, st_d, sky = (x[rows] for x in g["static"])
        return out, composite_layers(out.colors, out.alphas, layer_depth(out), st_c, st_a, st_d, sky)

    @staticmethod
    def _pooled_psnr(groups: list[dict], comps: list[Tensor], mask: bool = False) -> float:
        """PSNR over every view of every bucket (over their foreground masks with ``mask``), pixels pooled."""
        pred = torch.cat([c.detach().clamp(0, 1).reshape(-1, 3) for c in comps])[None, None]
        gt = torch.cat([g["gt"].reshape(-1, 3) for g in groups])[None, None]
        m = torch.cat([g["fg"].reshape(-1) for g in groups])[None, None] if mask else None
        return psnr(pred, gt, m)

    def _finetune(self, t: int, iters: int) -> dict:
        """``iters`` Adam steps of the dynamic layer on the train views at t (crop windows, cached static layer).

        An iteration renders up to ``views_per_iter`` random views of one bucket (chosen with probability
        proportional to its size, so every view is drawn equally often)."""
        groups = self._crop_batch(t)
        if groups is None or len(self.dynamic) == 0:
            return {"loss": float("nan"), "psnr_train": float("nan"), "mpsnr_train": float("nan")}
        opt = self.dyn_opt
        lr0 = opt.lr("means")
        opt.schedules["means"] = exponential_lr(lr0, lr0 * self.config["means_lr_final"], max(iters - 1, 1))
        strategy = self._strategy(iters)
        loss, comp, whole = torch.zeros(()), None, False
        thr = self.config.get("psnr_threshold")
        reached, reached_s, t_start = None, None, time.perf_counter()
        sizes = torch.tensor([len(g["cams"]) for g in groups], dtype=torch.float64)
        per_iter = self.config["views_per_iter"]
        for it in range(iters):
            gi = 0 if len(groups) == 1 else int(torch.multinomial(sizes, 1, generator=self.gen))
            g = groups[gi]
            n = len(g["cams"])
            whole = not (per_iter and n > per_iter) and len(groups) == 1  # this iteration renders every view
            rows = slice(None) if not (per_iter and n > per_iter) else torch.randperm(n, generator=self.gen)[:per_iter]
            out, comp = self._render_group(opt.gs, g, rows)
            strategy.step_pre_backward(out)
            if thr is not None and reached is None and psnr(comp.detach().clamp(0, 1), g["gt"][rows]) >= thr:
                reached, reached_s = it, time.perf_counter() - t_start  # `it` updates were needed (#iters)
            region = g["fg"][rows] | (out.alphas[..., 0].detach() > 0.05)
            loss = photometric_loss(comp, g["gt"][rows], region) + self._scale_penalty(opt.gs)
            opt.zero_grad()
            loss.backward()
            self._count(strategy.step_post_backward(opt, out, it, g["w"], g["h"], generator=self.gen))
            opt.step(it)
        opt.schedules.pop("means")
        for pg in opt.opt.param_groups:  # the next frame restarts from the base rate
            if pg["name"] == "means":
                pg["lr"] = lr0
        self.dynamic = opt.gs
        if whole:  # the last iteration saw every view: its composite is the evaluation
            comps = [comp]
        else:
            with torch.no_grad():
                comps = [self._render_group(self.dynamic, g)[1] for g in groups]
        ev = {"loss": float(loss.detach()) if iters else float("nan"), "psnr_train": self._pooled_psnr(groups, comps),
              "mpsnr_train": self._pooled_psnr(groups, comps, mask=True)}
        if thr is not None:
            ev["iters_to_threshold"], ev["seconds_to_threshold"] = reached, reached_s  # None: not reached
        return ev

    def _update_static_sh(self, t: int, iters: int) -> None:
        """SH-only update of the static layer (and the skybox texture) on the full train views at t: ``iters`` steps on
        ``static_sh_batch`` random views each (all views every step cost 10 s per update on demo)."""
        groups = self._size_groups(self.train_cameras(t))
        for it in range(iters):
            views = self._static_views(groups, it, self.config["static_sh_batch"])
            loss = self._static_loss(views, t)
            self.static_opt.zero_grad()
            self.sky_opt.zero_grad(set_to_none=True)
            loss.backward()
            self.static_opt.step()
            self.sky_opt.step()
        self.static = self.static_opt.gs
        self._static_cache.clear()

    def _static_views(self, groups: list[list], it: int, batch: int) -> list:
        """Iteration ``it`` of a static fit: up to ``batch`` random views of one size group (groups in turn)."""
        group = groups[it % len(groups)]
        pick = torch.randperm(len(group), generator=self.gen)[:batch].tolist()
        return [group[i] for i in pick]

    def _static_view(self, cam, t: int) -> dict[str, Tensor]:
        key = (cam.id, None if cam.is_static else t)
        if key not in self._static_cache:
            if len(self._static_cache) > 256:
                self._static_cache.clear()
            vm, ks = camera_tensors([cam], [t], None, self.device, self.dtype)
            with torch.no_grad():
                out = render_layer(self.static, vm, ks, cam.width, cam.height)
                sky = self.sky.lookup(ray_directions(cam, t, None, self.device, self.dtype))
            self._static_cache[key] = {"color": out.colors[0], "alpha": out.alphas[0], "depth": layer_depth(out)[0],
                                       "sky": sky}
        return self._static_cache[key]

    def _static_window(self, cam, t: int, win: Window) -> dict[str, Tensor]:
        """Static layer over a crop window: sliced from the full-view cache for fixed cameras; rendered over the
        window alone for moving cameras (their full view changes every frame)."""
        if cam.is_static:
            return {k: win.slice(v) for k, v in self._static_view(cam, t).items()}
        vm, ks = camera_tensors([cam], [t], [win], self.device, self.dtype)
        with torch.no_grad():
            out = render_layer(self.static, vm, ks, win.w, win.h)
            sky = self.sky.lookup(ray_directions(cam, t, win, self.device, self.dtype))
        return {"color": out.colors[0], "alpha": out.alphas[0], "depth": layer_depth(out)[0], "sky": sky}

    @torch.no_grad()
    def _evaluate_train(self, t: int) -> dict:
        groups = self._crop_batch(t)
        if groups is None:
            return {"loss": float("nan"), "psnr_train": float("nan"), "mpsnr_train": float("nan")}
        outs = [self._render_group(self.dynamic, g) for g in groups]
        comps = [comp.clamp(0, 1) for _, comp in outs]
        # the loss pooled over buckets: each bucket's loss weighted by its loss pixels
        regions = [g["fg"] | (out.alphas[..., 0] > 0.05) for g, (out, _) in zip(groups, outs, strict=True)]
        n_px = [float(r.sum()) for r in regions]
        losses = [float(photometric_loss(c, g["gt"], r)) for c, g, r in zip(comps, groups, regions, strict=True)]
        loss = sum(v * n for v, n in zip(losses, n_px, strict=True)) / max(sum(n_px), 1.0)
        return {"loss": loss, "psnr_train": self._pooled_psnr(groups, comps),
                "mpsnr_train": self._pooled_psnr(groups, comps, mask=True)}

    def _forget_images(self, t: int) -> None:
        """Keep frames t and t - 1 (predict(t + 1) reads frame t)."""
        for key in [k for k in self._images if k[2] < t - 1]:
            del self._images[key]

    # ================================================================== state
    def _scene_state(self) -> dict:
        return {"static": self.static.state_tensors(), "dynamic": self.dynamic.state_tensors(),
                "sky": self.sky.state_tensors(), "instances": list(self.instances)}

    def _load_scene(self, state: dict) -> None:
        self.static = GaussianSet.from_state_tensors(state["static"], self.device)
        self.dynamic = GaussianSet.from_state_tensors(state["dynamic"], self.device)
        self.sky = Skybox.from_state_tensors(state["sky"], self.device)
        self.instances = [int(i) for i in state["instances"]]

    def _stats(self, ev: dict, timer: _Timer, iterations: int, **extra) -> dict:
        return {
            "loss": ev["loss"], "psnr_train": ev["psnr_train"], "mpsnr_train": ev["mpsnr_train"],
            "iterations": int(iterations),
            "gaussians": {"static": len(self.static), "dynamic": len(self.dynamic),
                          "sky": int(self.sky.logits.shape[1] * self.sky.logits.shape[2])},
            "stage_seconds": {k: round(v, 6) for k, v in timer.seconds.items()},
            "densify": dict(self.densify_counts),
            **extra,
        }  # fmt: skip


__all__ = ["GaussianStreamingMethod", "DEFAULT_CONFIG", "INIT_KEYS", "MethodConfigError", "PARAM_NAMES"]
