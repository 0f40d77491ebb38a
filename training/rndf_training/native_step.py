"""The RMSE loss and its gradients for an RNDF network by the C kernel (CPU, float32).

    step = NativeLoss(network, threads=1)
    loss = step(q, p, y)        # sets every parameter's .grad, as loss.backward() would
    loss = step(q, p, y, w)     # the weighted RMSE sqrt(sum w (d - y)^2 / sum w)
    optimizer.step()

``rndf.native``'s ``train_gradients`` runs one forward pass keeping every layer's input and
GELU derivative and one reverse pass with the single cotangent w (d - y), per block of 32
rows in cache, accumulating the weights' gradients; this module scales them to the RMSE
loss (d RMSE / d theta = sum w (d - y) dd/dtheta / (sum(w) RMSE); sum(w) = B L unweighted)
and moves them from the kernel's
padded layouts into the parameters' ``.grad``. The kernel's weights are refreshed from the
network before every call, so the optimiser can be any torch optimiser on the network's
parameters. Its gradients equal autograd's to float32 rounding (tests/unit/test_native_step.py).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from rndf.native import NativeForward
from rndf.networks import RNDF

__all__ = ["NativeLoss"]


class NativeLoss:
    """RMSE of ``network(q, p)`` against ``y`` with its gradients; raises
    rndf.native.NativeUnavailable where the kernel cannot be built or take the network."""

    def __init__(self, network: RNDF, threads: int = 1) -> None:
        self.network = network
        self.threads = threads
        self.kernel = NativeForward(network, amx=False)  # gradients: float32 only; no bf16 parts per step
        params = dict(network.named_parameters())
        # per kernel layer: the padded gradient buffers, and per copy (head) its parameters
        self._buffers = [(torch.zeros_like(w), torch.zeros_like(b)) for *_, w, _, b in self.kernel.layers]
        self._params = [[(params[f"{prefix}.weight"], params[f"{prefix}.bias"]) for prefix in prefixes]
                        for _, _, prefixes, *_ in self.kernel.layers]

    def __call__(self, q: Tensor, p: Tensor, y: Tensor, weights: Tensor | None = None) -> Tensor:
        """q (B, m), p (B, 3), y (B, L) float32 CPU, optional loss weights (B, L) -> the RMSE,
        weighted where weights are given (a 0-d tensor, no graph); every parameter's ``.grad``
        is set to its gradient."""
        if q.shape[0] == 0:
            raise ValueError("a training batch needs at least one sample")
        self.kernel.refresh(self.network)
        for dw, db in self._buffers:
            dw.zero_()
            db.zero_()
        d = torch.empty_like(y)
        if weights is not None:
            weights = weights.contiguous()
        sse = self.kernel.train_gradients(q, p, y, d, self._buffers, self.threads, weights)
        count = y.numel() if weights is None else float(weights.sum(dtype=torch.float64))
        if not count > 0:
            raise ValueError("the loss weights must have a positive sum")
        rmse = math.sqrt(sse / count)
        scale = 1.0 / (count * rmse) if rmse > 0 else 0.0
        with torch.no_grad():
            for (dw, db), copies in zip(self._buffers, self._params, strict=True):
                n_out = copies[0][0].shape[0]
                # dW (heads, in, n_pad) -> (heads, out, in); the padded columns are not gradients
                weight_grads = (dw[:, :, :n_out].transpose(1, 2) * scale).unbind(0)
                bias_grads = (db[:, :n_out] * scale).unbind(0)
                for (weight, bias), gw, gb in zip(copies, weight_grads, bias_grads, strict=True):
                    _set_grad(weight, gw)
                    _set_grad(bias, gb)
        return torch.tensor(rmse, dtype=torch.float32)


def _set_grad(param: torch.nn.Parameter, grad: Tensor) -> None:
    if param.grad is None:
        param.grad = grad.contiguous()
    else:
        param.grad.copy_(grad)
