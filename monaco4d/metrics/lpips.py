"""Optional LPIPS (AlexNet variant), only from weights files the user already has on disk.

Nothing is ever downloaded: without weights the evaluator reports ``lpips: null``. The network
follows the published LPIPS v0.1 definition: inputs in [-1, 1] shifted and scaled per channel,
AlexNet ``features`` (torchvision layout, keys ``features.{0,3,6,8,10}.{weight,bias}``), the five
ReLU outputs unit-normalised over channels, squared differences weighted by the 1x1 "lin" layers
(keys ``lin{0..4}.model.1.weight``, as in the LPIPS release's ``alex.pth``), spatially averaged
and summed. Weights may be one file holding both key sets, or several files (comma-separated).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from monaco4d.errors import Monaco4DError

_CONVS = ((0, 3, 64, 11, 4, 2), (3, 64, 192, 5, 1, 2), (6, 192, 384, 3, 1, 1), (8, 384, 256, 3, 1, 1),
          (10, 256, 256, 3, 1, 1))  # (features index, in, out, kernel, stride, padding)
_SHIFT = (-0.030, -0.088, -0.188)
_SCALE = (0.458, 0.448, 0.450)


def _load_state(weights: str | Path | list) -> dict:
    import torch

    paths = weights if isinstance(weights, list | tuple) else [p for p in str(weights).split(",") if p]
    state: dict = {}
    for p in paths:
        p = Path(p)
        if not p.is_file():
            raise Monaco4DError(f"{p}: LPIPS weights file not found")
        try:
            obj = torch.load(p, map_location="cpu", weights_only=True)
        except Exception as err:  # torch raises many types on a bad file
            raise Monaco4DError(f"{p}: cannot read LPIPS weights ({type(err).__name__})") from None
        if not isinstance(obj, dict):
            raise Monaco4DError(f"{p}: LPIPS weights must be a state dict")
        state.update({k.removeprefix("module."): v for k, v in obj.items()})
    return state


class LPIPS:
    """``LPIPS.from_weights(path)(pred, gt) -> float``; images ``[H, W, 3]`` uint8 or float in [0, 1]."""

    def __init__(self, state: dict):
        import torch

        self.convs = []
        missing = []
        for idx, cin, cout, k, s, p in _CONVS:
            w, b = state.get(f"features.{idx}.weight"), state.get(f"features.{idx}.bias")
            if w is None or b is None:
                missing.append(f"features.{idx}")
                continue
            if tuple(w.shape) != (cout, cin, k, k):
                raise Monaco4DError(f"LPIPS weights: features.{idx}.weight has shape {tuple(w.shape)}, "
                                    f"expected {(cout, cin, k, k)}")
            self.convs.append((w.float(), b.float(), s, p))
        self.lins = []
        for i, (_, _, cout, *_rest) in enumerate(_CONVS):
            w = state.get(f"lin{i}.model.1.weight", state.get(f"lin{i}.weight"))
            if w is None:
                missing.append(f"lin{i}.model.1.weight")
                continue
            self.lins.append(w.float().reshape(1, cout, 1, 1))
        if missing:
            raise Monaco4DError(f"LPIPS weights: missing {', '.join(missing)}")
        self.shift = torch.tensor(_SHIFT).view(1, 3, 1, 1)
        self.scale = torch.tensor(_SCALE).view(1, 3, 1, 1)

    @classmethod
    def from_weights(cls, weights: str | Path | list) -> LPIPS:
        return cls(_load_state(weights))

    def _features(self, x):
        import torch.nn.functional as F

        x = (x - self.shift) / self.scale
        feats = []
        for i, (w, b, s, p) in enumerate(self.convs):
            if i in (1, 2):
                x = F.max_pool2d(x, kernel_size=3, stride=2)
            x = F.relu(F.conv2d(x, w, b, stride=s, padding=p))
            feats.append(x)
        return feats

    def __call__(self, pred, gt) -> float:
        import torch

        from monaco4d.metrics.psnr import _check_pair, to_float_rgb

        a, b = to_float_rgb(pred), to_float_rgb(gt)
        _check_pair(a, b)
        ta = torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1)[None], dtype=np.float32)) * 2 - 1
        tb = torch.from_numpy(np.ascontiguousarray(b.transpose(2, 0, 1)[None], dtype=np.float32)) * 2 - 1
        with torch.no_grad():
            total = 0.0
            for fa, fb, lin in zip(self._features(ta), self._features(tb), self.lins, strict=True):
                na = fa / (fa.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
                nb = fb / (fb.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
                total += float(((na - nb) ** 2 * lin).sum(1).mean())
        return total
