"""The pieces of a whole training update compiled as one graph (``system.compile``).

An eager update calls ``loss.backward()``, clips the gradients, steps ``torch.optim``
optimisers and Polyak-averages the targets: dozens of small kernels, each paid for in
dispatch overhead at the sizes this project trains. Compiled, the same update is one
function of tensors in and tensors out, which ``torch.compile(fullgraph=True)`` turns into
one graph: gradients come from ``torch.func.grad`` over the parameters that train
(``grads_of``), so no autograd graph outlives the call; clipping (``clip_``), Adam
(``adam_``, eager Adam's arithmetic on the optimiser's own state), the
three in turn for each network (``descend_``), and the Polyak average (``polyak_``) are
in-place tensor ops in the same graph.

Random draws stay outside the graph: the caller draws every noise tensor eagerly, in the
order the eager update draws it, and hands it in (an ordinary run's from the global
generator, a seed-batched run's from each seed's own), so a compiled run consumes the
same random numbers as an eager one and differs from it only by floating-point rounding.
The optimisers' state stays where ``torch.optim.Adam`` keeps it (``opt.state``), in its
own layout, so checkpoints, resumes and a switch between eager and compiled runs see one
state.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import torch
from torch import nn
from torch.optim.optimizer import _get_scalar_dtype


class Bound(nn.Module):
    """``fn`` as the forward of a module that holds ``owner``: ``functional_call`` on it
    swaps ``owner``'s parameters (named ``owner.<name>``) for the duration of ``fn``.
    Kept out of ``owner``'s own module tree (``CompiledUpdate`` holds it)."""

    def __init__(self, owner: nn.Module, fn: Callable[..., Any]) -> None:
        super().__init__()
        self.owner = owner
        self.fn = fn

    def forward(self, *args: Any, **kwargs: Any) -> Any:
        return self.fn(*args, **kwargs)


def grads_of(
    bound: Bound, names: Sequence[str], *args: Any, **kwargs: Any
) -> tuple[list[torch.Tensor], Any]:
    """Gradients of ``bound.fn(*args, **kwargs)``'s first output (summed: a per-seed loss
    vector gives each seed's own gradient in its slices) with respect to ``owner``'s
    parameters ``names``, and the function's whole output, detached. Every other
    parameter is a constant: no gradient is computed for it."""
    owner = bound.owner
    params: dict[str, torch.Tensor] = {f"owner.{n}": owner.get_parameter(n) for n in names}

    def loss(p: dict[str, torch.Tensor]) -> tuple[torch.Tensor, Any]:
        out = torch.func.functional_call(bound, p, args, kwargs)
        return out[0].sum(), tuple(o.detach() if isinstance(o, torch.Tensor) else o for o in out)

    grads, out = torch.func.grad(loss, has_aux=True)(params)
    return [grads[f"owner.{n}"] for n in names], out


def clip_(grads: list[torch.Tensor], max_norm: float, seeds: int) -> None:
    """``Algorithm._clip`` on gradients in hand: their total norm clipped to ``max_norm``
    (``nn.utils.clip_grad_norm_``'s formula), seed-batched each seed's own over its
    slices; 0: no clipping. In place, no host sync."""
    if max_norm <= 0 or not grads:
        return
    if not seeds:
        norms = torch._foreach_norm(grads, 2.0)
        total = torch.linalg.vector_norm(torch.stack(norms), 2.0)
        coef = (max_norm / (total + 1e-6)).clamp(max=1.0)
        torch._foreach_mul_(grads, coef)
        return
    sq = torch.stack([g.reshape(seeds, -1).pow(2).sum(-1) for g in grads]).sum(0)  # [S]
    coef = (max_norm / (sq.sqrt() + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.view(seeds, -1).mul_(coef[:, None])


class AdamSlots:
    """An Adam optimiser's parameters and state tensors as lists (``opt.state``'s own
    tensors, made as ``torch.optim.Adam`` makes them before its first step), read afresh
    at every call: a ``load_state_dict`` replaces them."""

    def __init__(self, opt: torch.optim.Optimizer) -> None:
        if not isinstance(opt, torch.optim.Adam) or len(opt.param_groups) != 1:
            raise ValueError("a compiled update steps Adam optimisers of one parameter group")
        group = opt.param_groups[0]
        if group["amsgrad"] or group["weight_decay"] or group["maximize"]:
            raise ValueError("a compiled update steps plain Adam (no amsgrad, weight decay)")
        self.opt = opt

    def tensors(self) -> tuple[list[torch.Tensor], list[torch.Tensor], list[torch.Tensor]]:
        """``(exp_avg, exp_avg_sq, step)`` of every parameter, in the group's order."""
        group = self.opt.param_groups[0]
        m, v, step = [], [], []
        for p in group["params"]:
            st = self.opt.state[p]
            if not st:
                on_device = group["capturable"] or group["fused"]
                st["step"] = (
                    torch.zeros(
                        (), dtype=_get_scalar_dtype(is_fused=group["fused"]), device=p.device
                    )
                    if on_device
                    else torch.tensor(0.0, dtype=_get_scalar_dtype())
                )
                st["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                st["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            m.append(st["exp_avg"])
            v.append(st["exp_avg_sq"])
            step.append(st["step"])
        return m, v, step

    def hyper(self) -> dict[str, float]:
        """The group's learning rate, betas and eps (as they are now: an update compiles
        them in, so a change recompiles)."""
        group = self.opt.param_groups[0]
        beta1, beta2 = group["betas"]
        return {"lr": group["lr"], "beta1": beta1, "beta2": beta2, "eps": group["eps"]}


def adam_(
    params: Sequence[torch.Tensor],
    grads: list[torch.Tensor],
    state: tuple[list[torch.Tensor], list[torch.Tensor], list[torch.Tensor]],
    hyper: dict[str, float],
) -> None:
    """One Adam step of ``params`` on ``grads`` in place, on ``AdamSlots.tensors``: the
    arithmetic of torch's eager (non-capturable) Adam, op for op, with its step counts
    kept as tensors (the form torch.compile traces).

    Why not torch's capturable Adam, which also keeps tensor steps: it forms the bias
    corrections ``1 - beta^t`` in the step tensor's float32, where the eager optimisers
    (foreach and fused) form them in double and round once. At t = 1, ``1 - 0.999``
    carries a relative error of 1.3e-5 in float32, so every parameter's first step
    differed from eager's by 6.6e-6 of the learning rate, in float64 too
    (results/compile-check/README.md). Here the corrections are formed in float64 and
    rounded to the parameters' dtype as eager rounds its Python scalars, so a float64
    run matches eager to float64 rounding."""
    m, v, step = state
    lr, beta1, beta2, eps = hyper["lr"], hyper["beta1"], hyper["beta2"], hyper["eps"]
    torch._foreach_add_(step, 1)
    torch._foreach_lerp_(m, grads, 1 - beta1)  # m <- beta1 m + (1 - beta1) g
    torch._foreach_mul_(v, beta2)
    torch._foreach_addcmul_(v, grads, grads, 1 - beta2)  # v <- beta2 v + (1 - beta2) g^2
    for p, m_i, v_i, t in zip(params, m, v, step, strict=True):
        t64 = t.to(torch.float64)
        # step_size = -lr / (1 - beta1^t); sqrt(1 - beta2^t): double, rounded once
        step_size = (-(lr / (1 - beta1**t64))).to(p.dtype)
        bc2_sqrt = (1 - beta2**t64).sqrt().to(p.dtype)
        denom = v_i.sqrt() / bc2_sqrt + eps
        p.add_(step_size * m_i / denom)  # addcdiv's order: (value * m) / denom


class Descent(NamedTuple):
    """One optimiser's share of a ``descend_`` step: the names of ``owner``'s parameters
    it steps (in its parameter group's order), its state lists (``AdamSlots.tensors``)
    and settings (``AdamSlots.hyper``), and whether its gradients are clipped first."""

    names: Sequence[str]
    state: tuple[list[torch.Tensor], list[torch.Tensor], list[torch.Tensor]]
    hyper: dict[str, float]
    clip: bool = True


def descend_(
    bound: Bound,
    descents: Sequence[Descent],
    max_norm: float,
    seeds: int,
    /,
    *args: Any,
    **kwargs: Any,
) -> Any:
    """One gradient step of ``bound.fn(*args, **kwargs)``'s first output, in place: its
    gradients with respect to every descent's parameters at once (``grads_of``), then,
    one optimiser after the other in ``descents``' order, each one's gradients clipped
    (``clip_``, where ``clip``: the total norm is that optimiser's own) and its Adam step
    (``adam_``). Returns the function's whole output, detached."""
    grads, out = grads_of(bound, [n for d in descents for n in d.names], *args, **kwargs)
    owner, start = bound.owner, 0
    for d in descents:
        part = grads[start : start + len(d.names)]
        start += len(d.names)
        if d.clip:
            clip_(part, max_norm, seeds)
        adam_([owner.get_parameter(n) for n in d.names], part, d.state, d.hyper)
    return out


def polyak_(target: nn.Module, source: nn.Module, tau: float) -> None:
    """``nn.polyak_update`` inside a compiled update: ``target <- lerp(target, source, tau)``."""
    torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)


class CompiledUpdate:
    """``fn(*args, slots)`` compiled as one graph (fullgraph, static shapes), called under
    ``torch.no_grad`` (its gradients are ``grads_of``'s, whatever the caller's mode).
    ``slots``: the optimisers' state lists (``AdamSlots.tensors``), stepped in place.

    Dynamo checks its guards (over a hundred tensors' metadata, and the modules and
    settings the graph read) at every call, about a millisecond here. A call whose inputs
    match the previous call's (``_key``: the same metadata of every tensor in ``args``, the
    same state tensors in ``slots``, the same ``static`` settings) already passed them, so
    it runs with Dynamo's guard evaluation skipped; any other call checks them all (and
    recompiles where they fail). Not an ``nn.Module``: an algorithm holds it without it
    joining the algorithm's parameters or state."""

    def __init__(self, fn: Callable[..., Any]) -> None:
        self.raw = fn
        self.fn = torch.compile(fn, fullgraph=True, dynamic=False)
        self._last: tuple | None = None

    def __deepcopy__(self, memo: dict[int, Any]) -> CompiledUpdate:
        # A copied algorithm's update is its own: ``raw`` (a bound method) is copied with
        # its instance, and compiled for it.
        return CompiledUpdate(copy.deepcopy(self.raw, memo))

    def __call__(self, *args: Any, slots: dict[str, Any], static: tuple = ()) -> Any:
        key = _key(args, slots, static)
        with torch.no_grad():
            if key == self._last:
                with torch.compiler.set_stance("default", skip_guard_eval_unsafe=True):
                    return self.fn(*args, slots)
            out = self.fn(*args, slots)
        self._last = key
        return out


def _key(args: tuple, slots: dict[str, Any], static: tuple) -> tuple:
    """What decides which compiled graph a call may run: the metadata of every tensor in
    ``args`` (and where each ``None`` is), the identity of every state tensor in
    ``slots`` (an optimiser's ``load_state_dict`` replaces them) and ``static``."""

    def meta(x: Any) -> Any:
        if isinstance(x, torch.Tensor):
            return (x.shape, x.stride(), x.dtype, x.device, x.requires_grad)
        if isinstance(x, (tuple, list)):
            return tuple(meta(v) for v in x)
        return x if x is None else type(x)

    ids = tuple(id(t) for lists in slots.values() for tensors in lists for t in tensors)
    return (tuple(meta(a) for a in args), ids, static, torch.is_grad_enabled())
