"""FastFlowGS: the streaming base plus motion prediction before the per-frame finetune (paper Sec. 4, Alg. 1).

Per frame t > 0, :meth:`FastFlowGS.predict` runs, before the core's dynamic finetune and static SH-only
update (:meth:`GaussianStreamingMethod.step`):

1. dynamic Gaussians of t-1 identified by projection into the t-1 train masks;
2. correspondence levels t-1 -> t per train view (``fastflowgs.tracks.estimate_levels``): trackers,
   Voronoi densification, cross-level agreement C_l (``agreement=False``: C_l = C_vor);
3. Gaussian-to-pixel association from the t-1 render's top-K ids and weights (Eq. 3);
4. weighted DLT triangulation per level with the 25-degree filter and Eq. 5 covariance;
5. information-form Kalman fusion with q_t = median displacement (``kalman=False``: the levels' mean);
6. geometric validation against the t masks, then uncertainty-driven clone/split (high tr Sigma;
   ``uncertainty_densify=False``: none).

The per-Gaussian posterior covariance P lives in the dynamic layer's ``params["pos_cov"]`` ([N, 3, 3],
not optimised), so every row operation of the core (clone, split, prune, move) carries it along.
Config keys and the ablation switches: :data:`FASTFLOWGS_DEFAULTS`; design notes: docs/fastflowgs.md.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from fastflowgs.motion import ViewGroup, predict_motion, select_uncertain
from fastflowgs.streaming import GaussianStreamingMethod, MethodConfigError
from fastflowgs.tracks import LevelConfig, estimate_levels, parse_levels
from monaco4d.errors import Monaco4DError

ORACLE_NAME = "gt-optical-flow"
COV_KEY = "pos_cov"
TRACKERS = ("default", "oracle")

FASTFLOWGS_DEFAULTS: dict = {
    "levels": "sparse,medium,dense",  # correspondence levels (fastflowgs.tracks.LEVELS), comma-separated or a list
    "tracker": "default",  # "oracle": GT optical flow as the only level (upper bound; flagged in submission.json)
    "agreement": True,  # cross-level agreement C_l (Eq. 1); False: C_l = C_vor
    "kalman": True,  # information-form fusion with the temporal prior (Eqs. 6-8); False: mean of the levels
    "uncertainty_densify": True,  # clone / split high-tr(Sigma) Gaussians before the finetune
    "top_k": 8,  # Gaussians per pixel kept for the association
    "max_angle_deg": 25.0,  # collinearity filter of the triangulation (None / 0: off)
    "validation_tolerance": 2,  # "fewer than V - 2 views inside the mask -> invalid"
    "untriangulated_follow": True,  # untriangulated Gaussians take their instance's median displacement
    "single_view": True,  # seen moving in one view only: along the horizontal plane to that ray (a departure)
    "densify_ratio": 2.0,  # tr Sigma above this x the median -> densified
    "densify_max_fraction": 0.05,  # at most this share of the candidates per frame
}


def _flag(cfg: dict, key: str) -> bool:
    v = cfg[key]
    if not isinstance(v, bool):
        raise MethodConfigError(f"config {key!r} must be true or false, got {v!r}")
    return v


class FastFlowGS(GaussianStreamingMethod):
    """The reference method: predicted motion, then the core's fast per-frame finetune."""

    name = "fastflowgs"
    display_name = "FastFlowGS"
    description = ("multi-level tracks -> association -> weighted triangulation -> Kalman fusion -> finetune; "
                   "static layer from the train / init views' depth at t = 0 (range sensor)")

    @classmethod
    def default_config(cls) -> dict:
        cfg = super().default_config()
        cfg.update(FASTFLOWGS_DEFAULTS)
        return cfg

    def __init__(self, config: dict | None = None, device: str = "cpu"):
        super().__init__(config, device)
        cfg = self.config
        tracker = cfg["tracker"] or "default"
        if tracker not in TRACKERS:
            raise MethodConfigError(f"config 'tracker' must be one of {', '.join(TRACKERS)}, got {tracker!r}")
        self.levels = ["oracle"] if tracker == "oracle" else parse_levels(cfg["levels"])
        self.use_agreement = _flag(cfg, "agreement")
        self.use_kalman = _flag(cfg, "kalman")
        self.use_densify = _flag(cfg, "uncertainty_densify")
        self.follow = _flag(cfg, "untriangulated_follow")
        self.single_view = _flag(cfg, "single_view")
        if not isinstance(cfg["top_k"], int) or isinstance(cfg["top_k"], bool) or cfg["top_k"] < 1:
            raise MethodConfigError(f"config 'top_k' must be a positive integer, got {cfg['top_k']!r}")
        angle = cfg["max_angle_deg"]
        if angle is not None and not (isinstance(angle, int | float) and 0 <= angle < 90):
            raise MethodConfigError(f"config 'max_angle_deg' must be in [0, 90) or null, got {angle!r}")
        self.max_angle = float(angle) if angle else None
        for key in ("densify_ratio", "densify_max_fraction"):
            if not isinstance(cfg[key], int | float) or isinstance(cfg[key], bool) or cfg[key] < 0:
                raise MethodConfigError(f"config {key!r} must be a non-negative number, got {cfg[key]!r}")
        self.oracle = ORACLE_NAME if "oracle" in self.levels else None
        self.level_config = LevelConfig()
        self.q_prev: float | None = None
        self._oracle_access = None
        self._pred_seconds: dict[str, float] = {}

    # ------------------------------------------------------------------ protocol
    def initialize(self, data) -> dict:
        train = data.cameras(split="train")
        if not train:
            raise Monaco4DError(f"{data.id}: no train camera; FastFlowGS needs train views")
        missing = [c.id for c in train if not data.has_layer("mask", c)]
        if missing:
            raise Monaco4DError(f"{data.id}: train camera(s) {', '.join(missing)} have no mask layer; "
                                "FastFlowGS identifies dynamic Gaussians by the train masks")
        stats = super().initialize(data)
        self._oracle_access = data.oracle(ORACLE_NAME) if self.oracle else None
        self.q_prev = None
        self._attach_cov(reset=True)
        return stats

    def step(self, t: int) -> dict:
        self._pred_seconds = {}
        stats = super().step(t)
        stats["stage_seconds"].update({k: round(v, 6) for k, v in self._pred_seconds.items()})
        return stats

    # ------------------------------------------------------------------ the prediction (Alg. 1 steps 1-6)
    def predict(self, t: int) -> dict:
        self._attach_cov()
        cams = [c for c in self.train_cameras(t) if c.exists_at(t - 1)]
        if not cams or len(self.dynamic) == 0:
            return {}
        sec = {"trackers": 0.0, "agreement": 0.0}
        groups = []
        for group in self._size_groups(cams):
            groups.append(self._view_group(group, t, sec))
        means = self.dynamic_means().double()
        P = self.dynamic.params[COV_KEY].detach().double()
        inst = self.dynamic.instance.long()
        pred = predict_motion(means, P, inst, groups, self.q_prev, kalman=self.use_kalman,
                              max_angle_deg=self.max_angle, tolerance=int(self.config["validation_tolerance"]),
                              untriangulated_follow=self.follow, single_view=self.single_view)
        sec.update(pred.seconds)
        self.set_dynamic_means(pred.means.to(self.dtype))
        self.dynamic.params[COV_KEY] = pred.cov.to(self.dtype)
        self.q_prev = pred.q
        t0 = time.perf_counter()
        cloned = split = 0
        if self.use_densify:
            tr = pred.cov.diagonal(dim1=-2, dim2=-1).sum(-1)
            max_scale = self.dynamic.scales().detach().max(-1).values.double()
            clone_idx, split_idx = select_uncertain(tr, max_scale, pred.valid & pred.fused,
                                                    ratio=float(self.config["densify_ratio"]),
                                                    max_fraction=float(self.config["densify_max_fraction"]))
            if len(clone_idx):
                self.clone_dynamic(clone_idx)  # appended: the split indices below stay valid
            if len(split_idx):
                self.split_dynamic(split_idx)
            cloned, split = len(clone_idx), len(split_idx)
        sec["densification"] = time.perf_counter() - t0
        self._pred_seconds = {k: float(v) for k, v in sec.items()}
        out = pred.stats(self.levels)
        out.update({"uncertainty_cloned": cloned, "uncertainty_split": split})
        return {"prediction": out}

    def _view_group(self, cams: list, t: int, sec: dict[str, float]) -> ViewGroup:
        """The t-1 render, per-level flows and masks of train views of one size."""
        t0 = time.perf_counter()
        out = self.render_train_views(t - 1, top_k=int(self.config["top_k"]), cams=cams)
        sec["render_prev"] = sec.get("render_prev", 0.0) + time.perf_counter() - t0
        flows, conf = [], []
        for cam in cams:
            oracle_flow = self._oracle_access.optical_flow(cam, t - 1) if self._oracle_access else None
            lf = estimate_levels(self.data.rgb(cam, t - 1), self.data.rgb(cam, t), self.foreground(cam, t - 1),
                                 self.levels, oracle_flow=oracle_flow, static_camera=cam.is_static,
                                 config=self.level_config)
            s = dict(lf.seconds)
            sec["agreement"] += s.pop("agreement", 0.0)
            s.pop("total", None)
            sec["trackers"] += sum(s.values())
            finite = np.isfinite(lf.flows).all(-1)
            flows.append(np.where(finite[..., None], lf.flows, 0.0))
            conf.append((lf.conf if self.use_agreement else lf.c_vor) * finite)
        dev, dt = self.device, torch.float64

        def stack(arrs) -> torch.Tensor:
            return torch.as_tensor(np.stack(arrs), device=dev)

        return ViewGroup(
            topk_ids=out.topk_ids, topk_weights=out.topk_weights.to(dt), means2d=out.means2d.to(dt),
            flows=stack(flows).to(dt).transpose(0, 1).contiguous(),  # [V, L, ...] -> [L, V, ...]
            conf=stack(conf).to(dt).transpose(0, 1).contiguous(),
            masks_prev=stack([self.mask(c, t - 1).astype(np.int64) for c in cams]),
            masks=stack([self.mask(c, t).astype(np.int64) for c in cams]),
            Ks_prev=stack([c.K(t - 1) for c in cams]).to(dt), w2cs_prev=stack([c.w2c(t - 1) for c in cams]).to(dt),
            Ks=stack([c.K(t) for c in cams]).to(dt), w2cs=stack([c.w2c(t) for c in cams]).to(dt),
        )  # fmt: skip

    # ------------------------------------------------------------------ covariance bookkeeping / state
    def _attach_cov(self, reset: bool = False) -> None:
        """Make sure the dynamic layer carries P [N, 3, 3] (zero at t = 0: the initialisation is the prior)."""
        n = len(self.dynamic)
        cur = self.dynamic.params.get(COV_KEY)
        if reset or cur is None or cur.shape != (n, 3, 3):
            self.dynamic.params[COV_KEY] = torch.zeros(n, 3, 3, dtype=self.dtype, device=self.device)

    def _extra_state(self) -> dict:
        cov = self.dynamic.params.get(COV_KEY)
        return {"pos_cov": None if cov is None else cov.detach().cpu(),
                "q_prev": math.nan if self.q_prev is None else float(self.q_prev)}

    def _load_extra_state(self, extra: dict) -> None:
        cov = extra.get("pos_cov")
        if cov is not None and cov.shape == (len(self.dynamic), 3, 3):
            self.dynamic.params[COV_KEY] = cov.to(self.device, self.dtype)
        else:
            self._attach_cov(reset=True)
        q = extra.get("q_prev", math.nan)
        self.q_prev = None if q is None or math.isnan(q) else float(q)


__all__ = ["FastFlowGS", "FASTFLOWGS_DEFAULTS", "ORACLE_NAME"]
