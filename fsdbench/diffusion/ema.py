"""Exponential moving average of model parameters."""

from __future__ import annotations

import copy


class EMA:
    def __init__(self, model, decay: float = 0.999, warmup: int = 100):
        import torch

        self.decay, self.warmup = decay, warmup
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self._torch = torch

    def update(self, model, step: int) -> None:
        # Copy the weights during warm-up (the early average is dominated by random init otherwise).
        d = 0.0 if step < self.warmup else self.decay
        torch = self._torch
        with torch.no_grad():
            # one multi-tensor op for all parameters: pe ← pe + (1 − d)(pm − pe)
            torch._foreach_lerp_(list(self.model.parameters()), [p.detach() for p in model.parameters()], 1 - d)
            for be, bm in zip(self.model.buffers(), model.buffers(), strict=True):
                be.copy_(bm)

    def state_dict(self):
        return self.model.state_dict()

    def load_state_dict(self, sd) -> None:
        self.model.load_state_dict(sd)
