"""The RMSE loss and its gradients for an RNDF network by the C kernel (CPU, float32).

    step = NativeLoss(network, threads=1)
    optimizer = torch.optim.Adam(step.parameters(), fused=True)   # or network.parameters()
    loss = step(q, p, y)        # sets every parameter's .grad, as loss.backward() would
    loss = step(q, p, y, w)     # the weighted RMSE sqrt(sum w (d - y)^2 / sum w)
    optimizer.step()

``rndf.native``'s ``train_gradients`` runs one forward pass keeping every layer's input and
GELU derivative and one reverse pass with the single cotangent w (d - y), per block of 32
rows in cache, accumulating the weights' gradients; this module scales them to the RMSE
loss (d RMSE / d theta = sum w (d - y) dd/dtheta / (sum(w) RMSE); sum(w) = B L unweighted).
Its gradients equal autograd's to float32 rounding (tests/unit/test_native_step.py).

The step's fixed cost is kept small by the layout of the parameters: ``NativeLoss`` moves
the network's parameters into one flat tensor, ``flat``, ordered by the kernel's layers
(per layer, every head's weight (heads, out, in), then every head's bias (heads, out)), and
leaves each parameter, and its ``.grad``, a view into ``flat`` and ``flat.grad``. Copying
the weights into the kernel is then one copy per layout per layer, not one per parameter,
the gradients come out the same way, and an optimiser given ``parameters()`` (the one flat
tensor) steps and clips one tensor instead of 122 (K=64). The network itself is unchanged
for everything else: its forward pass, ``state_dict`` and checkpoints see the same
parameters. Optimiser states are kept on disk per parameter, as over
``network.parameters()``: ``flat_optimizer_state`` and ``per_parameter_optimizer_state``
convert, so a run may resume with or without the kernel.
"""

from __future__ import annotations

import ctypes
import math

import torch
from torch import Tensor

from rndf.native import NativeForward, NativeUnavailable
from rndf.networks import RNDF

__all__ = ["NativeLoss"]


class NativeLoss:
    """RMSE of ``network(q, p)`` against ``y`` with its gradients; raises
    rndf.native.NativeUnavailable where the kernel cannot be built or take the network.
    Makes ``network``'s parameters views into ``self.flat`` (see the module's docstring)."""

    def __init__(self, network: RNDF, threads: int = 1, library: ctypes.CDLL | None = None) -> None:
        """``library``: a kernel build of one's own (rndf.native.build_library; the tests'
        narrower vector builds); default the one for this machine."""
        self.network = network
        self.threads = threads
        # gradients: float32 only; no bf16 parts per step
        self.kernel = NativeForward(network, amx=False, library=library)
        named = dict(network.named_parameters())
        # per kernel layer: the parameter names of each copy (head), and W's (heads, out, in) shape
        layer_names = [[(f"{prefix}.weight", f"{prefix}.bias") for prefix in layer.prefixes]
                       for layer in self.kernel.layers]
        covered = [name for names in layer_names for pair in names for name in pair]
        if sorted(covered) != sorted(named):
            raise NativeUnavailable("the kernel's layers do not hold exactly the network's parameters")
        total = sum(named[name].numel() for name in covered)
        self.flat = torch.nn.Parameter(torch.empty(total, dtype=torch.float32))
        self._flat_grad = self.flat.grad = torch.zeros_like(self.flat)
        self.stacks: list[tuple[Tensor, Tensor]] = []       # per layer: W (heads, out, in), b (heads, out)
        self.grad_stacks: list[tuple[Tensor, Tensor]] = []  # the same of flat.grad
        self._slices: dict[str, slice] = {}                 # each parameter's place in flat
        offset = 0
        for names in layer_names:
            n_heads = len(names)
            n_out, n_in = named[names[0][0]].shape
            w_at, b_at = offset, offset + n_heads * n_out * n_in
            offset = b_at + n_heads * n_out
            for data, stacks in ((self.flat.data, self.stacks), (self._flat_grad, self.grad_stacks)):
                stacks.append((data[w_at:b_at].view(n_heads, n_out, n_in),
                               data[b_at:offset].view(n_heads, n_out)))
            for head, (weight, bias) in enumerate(names):
                self._slices[weight] = slice(w_at + head * n_out * n_in, w_at + (head + 1) * n_out * n_in)
                self._slices[bias] = slice(b_at + head * n_out, b_at + (head + 1) * n_out)
        self._params: list[tuple[torch.nn.Parameter, Tensor]] = []  # (parameter, its gradient's view)
        with torch.no_grad():
            for name, param in network.named_parameters():
                place = self._slices[name]
                self.flat.data[place] = param.detach().to("cpu", torch.float32).reshape(-1)
                param.data = self.flat.data[place].view(param.shape)
                grad = self._flat_grad[place].view(param.shape)
                param.grad = grad
                self._params.append((param, grad))
        self._order = [name for name, _ in network.named_parameters()]  # network.parameters()' order
        # the kernel's padded gradient buffers (per layer, like its W^T and b), in one tensor to zero at once
        sizes = [(layer.w.numel(), layer.b.numel()) for layer in self.kernel.layers]
        self._grad_buffer = torch.zeros(sum(a + b for a, b in sizes))
        self._buffers: list[tuple[Tensor, Tensor]] = []
        offset = 0
        for layer, (w_size, b_size) in zip(self.kernel.layers, sizes, strict=True):
            w_end = offset + w_size
            self._buffers.append((self._grad_buffer[offset:w_end].view(layer.w.shape),
                                  self._grad_buffer[w_end:w_end + b_size].view(layer.b.shape)))
            offset += w_size + b_size

    def parameters(self) -> list[torch.nn.Parameter]:
        """The one flat parameter that holds the network's, for an optimiser."""
        return [self.flat]

    def __call__(self, q: Tensor, p: Tensor, y: Tensor, weights: Tensor | None = None) -> Tensor:
        """q (B, m), p (B, 3), y (B, L) float32 CPU, optional loss weights (B, L) -> the RMSE,
        weighted where weights are given (a 0-d tensor, no graph); every parameter's ``.grad``
        (and ``flat.grad``) is set to its gradient."""
        if q.shape[0] == 0:
            raise ValueError("a training batch needs at least one sample")
        self.kernel.load_stacks(self.stacks)
        self._grad_buffer.zero_()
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
            for (dw, db), (grad_w, grad_b) in zip(self._buffers, self.grad_stacks, strict=True):
                n_out = grad_w.shape[1]
                grad_w.copy_(dw[:, :, :n_out].transpose(1, 2))  # dW (heads, in, n_pad) -> (heads, out, in)
                grad_b.copy_(db[:, :n_out])                     # the padded columns are not gradients
            self._flat_grad.mul_(scale)
        if self.flat.grad is not self._flat_grad:  # a caller's zero_grad(set_to_none=True) unbinds them
            self.flat.grad = self._flat_grad
        for param, grad in self._params:
            if param.grad is not grad:
                param.grad = grad
        return torch.tensor(rmse, dtype=torch.float32)

    def flat_optimizer_state(self, state_dict: dict) -> dict:
        """An optimiser's ``state_dict`` over ``network.parameters()`` (one group) -> the same
        over ``parameters()``: per-element states (shaped like their parameter) gathered into
        flat's layout, per-parameter scalars (Adam's step) kept once (they must agree)."""
        (group,) = _one_group(state_dict, len(self._order))
        states = [state_dict["state"].get(index) for index in group["params"]]
        flat_state: dict = {}
        if any(state is not None for state in states):
            if any(state is None or state.keys() != states[0].keys() for state in states):
                raise ValueError("the optimiser state does not hold the same entries for every parameter")
            params = [self.network.get_parameter(name) for name in self._order]
            for key, first in states[0].items():
                values = [state[key] for state in states]
                per_element = [_per_element(v, param) for v, param in zip(values, params, strict=True)]
                if all(per_element):
                    merged = torch.empty(self.flat.shape, dtype=first.dtype)
                    for name, value in zip(self._order, values, strict=True):
                        merged[self._slices[name]] = value.reshape(-1)
                    flat_state[key] = merged
                elif not any(per_element) and all(torch.equal(torch.as_tensor(value), torch.as_tensor(first))
                                                  for value in values):
                    flat_state[key] = first
                else:
                    raise ValueError(f"the optimiser state's {key!r} is neither per element of every "
                                     "parameter nor one value shared by all")
        return {"state": {0: flat_state} if flat_state else {},
                "param_groups": [{**group, "params": [0]}]}

    def per_parameter_optimizer_state(self, state_dict: dict) -> dict:
        """The inverse of ``flat_optimizer_state``: a ``state_dict`` over ``parameters()`` ->
        the same over ``network.parameters()``, in their order."""
        (group,) = _one_group(state_dict, 1)
        flat_state = state_dict["state"].get(group["params"][0])
        states = {}
        if flat_state:
            for index, name in enumerate(self._order):
                shape = self.network.get_parameter(name).shape
                # a copy of each entry each: an optimiser steps its parameters' step counts in place
                states[index] = {key: (value[self._slices[name]].view(shape).clone()
                                       if _per_element(value, self.flat) else _copy(value))
                                 for key, value in flat_state.items()}
        return {"state": states, "param_groups": [{**group, "params": list(range(len(self._order)))}]}


def _one_group(state_dict: dict, n_params: int) -> list[dict]:
    groups = state_dict["param_groups"]
    if len(groups) != 1 or len(groups[0]["params"]) != n_params:
        raise ValueError(f"expected an optimiser state of one group of {n_params} parameters, got "
                         f"{[len(g['params']) for g in groups]}")
    return groups


def _per_element(value, param: Tensor) -> bool:
    """Whether an optimiser state entry is per element of its parameter (Adam's moments),
    not a per-parameter scalar (its step)."""
    return isinstance(value, Tensor) and value.dim() > 0 and value.shape == param.shape


def _copy(value):
    return value.clone() if isinstance(value, Tensor) else value
