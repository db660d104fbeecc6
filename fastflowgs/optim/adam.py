"""Adam over a GaussianSet with one parameter group per tensor, per-group learning rates and schedules.

Densification changes the number of Gaussians; :meth:`GaussianOptimizer.keep`, :meth:`append` and
:meth:`replace_rows` rewrite the parameters *and* Adam's moments row for row so both stay aligned
(the moments of cloned rows are copied, those of new split rows start at zero, as in gsplat).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from fastflowgs.gaussians.model import GaussianSet

# 3DGS defaults (Kerbl et al. 2023), means' rate scaled by the scene extent by the caller.
DEFAULT_LRS = {"means": 1.6e-4, "quats": 1e-3, "log_scales": 5e-3, "opacity_logits": 5e-2, "sh0": 2.5e-3,
               "shN": 2.5e-3 / 20}


def exponential_lr(lr_init: float, lr_final: float, max_steps: int) -> Callable[[int], float]:
    """Log-linear interpolation from ``lr_init`` (step 0) to ``lr_final`` (step ``max_steps`` and after)."""

    def f(step: int) -> float:
        if max_steps <= 0:
            return lr_final
        u = min(max(step / max_steps, 0.0), 1.0)
        return math.exp(math.log(lr_init) * (1 - u) + math.log(lr_final) * u)

    return f


class GaussianOptimizer:
    """``torch.optim.Adam`` with one group per named tensor of ``gs.params`` (only names in ``lrs``).

    ``schedules`` maps a name to ``step -> lr``, applied by :meth:`step` before each update."""

    def __init__(self, gs: GaussianSet, lrs: dict[str, float],
                 schedules: dict[str, Callable[[int], float]] | None = None, eps: float = 1e-15):
        self.gs = gs
        self.names = [n for n in lrs if lrs[n] > 0]
        for n in gs.params:
            gs.params[n].requires_grad_(n in self.names)
        groups = [{"params": [gs.params[n]], "lr": float(lrs[n]), "name": n} for n in self.names]
        self.opt = torch.optim.Adam(groups, eps=eps, betas=(0.9, 0.999), fused=True)  # one kernel per tensor: 2.7x
        self.schedules = dict(schedules or {})
        self.steps = 0

    def zero_grad(self) -> None:
        self.opt.zero_grad(set_to_none=True)

    def step(self, it: int | None = None) -> None:
        """One Adam update; schedules are evaluated at ``it`` (default: the number of steps taken so far)."""
        for g in self.opt.param_groups:
            if g["name"] in self.schedules:
                g["lr"] = self.schedules[g["name"]](self.steps if it is None else it)
        self.opt.step()
        self.steps += 1

    def lr(self, name: str) -> float:
        return next(g["lr"] for g in self.opt.param_groups if g["name"] == name)

    # -- row surgery -----------------------------------------------------------------------------------------
    def _rewrite(self, fn_param: Callable[[str, Tensor], Tensor], fn_state: Callable[[str, Tensor], Tensor],
                 instance: Tensor) -> None:
        for name, p in list(self.gs.params.items()):
            new = fn_param(name, p.detach()).contiguous()
            if name in self.names:
                group = next(g for g in self.opt.param_groups if g["name"] == name)
                new_p = new.requires_grad_(True)
                state = self.opt.state.pop(p, None)
                if state:
                    for key in ("exp_avg", "exp_avg_sq"):
                        state[key] = fn_state(key, state[key]).contiguous()
                    self.opt.state[new_p] = state
                group["params"][0] = new_p
                self.gs.params[name] = new_p
            else:
                self.gs.params[name] = new.requires_grad_(False)
        self.gs.instance = instance

    def keep(self, mask: Tensor) -> None:
        """Keep the rows where ``mask [N]`` is True (prune the others)."""
        assert mask.shape == (len(self.gs),) and mask.dtype == torch.bool, mask.shape
        self._rewrite(lambda _n, v: v[mask], lambda _k, s: s[mask], self.gs.instance[mask])

    def append(self, new: dict[str, Tensor], instance: Tensor, copy_state_from: Tensor | None = None) -> None:
        """Append rows ``new[name] [M, ...]``; their Adam moments are copied from rows ``copy_state_from [M]``
        (a clone) or zero (a split)."""
        m = instance.shape[0]
        for name in self.gs.params:
            assert new[name].shape[1:] == self.gs.params[name].shape[1:] and new[name].shape[0] == m, name

        def state(key: str, s: Tensor) -> Tensor:
            add = s[copy_state_from] if copy_state_from is not None else torch.zeros((m, *s.shape[1:]), dtype=s.dtype,
                                                                                     device=s.device)
            return torch.cat([s, add])

        self._rewrite(lambda n, v: torch.cat([v, new[n].to(v)]), state, torch.cat([self.gs.instance, instance]))

    def replace_rows(self, rows: Tensor, values: dict[str, Tensor], reset_state: bool = False) -> None:
        """Overwrite the parameters of ``rows [M]`` (int64) with ``values[name] [M, ...]`` for the given names;
        with ``reset_state`` their Adam moments restart at zero (e.g. after an opacity reset or a move)."""

        def param(n: str, v: Tensor) -> Tensor:
            v = v.clone()
            if n in values:
                v[rows] = values[n].to(v)
            return v

        def state(_k: str, s: Tensor) -> Tensor:
            if not reset_state:
                return s
            s = s.clone()
            s[rows] = 0
            return s

        self._rewrite(param, state, self.gs.instance)

    def state_dict(self) -> dict:
        return {"opt": self.opt.state_dict(), "steps": self.steps}

    def load_state_dict(self, sd: dict) -> None:
        self.opt.load_state_dict(sd["opt"])
        self.steps = int(sd["steps"])
