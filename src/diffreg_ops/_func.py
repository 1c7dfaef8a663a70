"""``torch.func`` and higher-order autograd support for the layers' custom Functions.

Every custom :class:`torch.autograd.Function` of the layers is already batch-first: it maps
tensors of shape :math:`(B, \\dots)` to tensors of shape :math:`(B, \\dots)`, sample by
sample. So its ``vmap`` rule is one line of bookkeeping, :func:`fold_vmap`: the vmapped
dimension is folded into the batch dimension, the Function runs once on the
:math:`(V B, \\dots)` batch, and the result is unfolded.

:class:`NoDoubleBackward` marks a gradient that is correct to first order only: it is the
identity, and differentiating it raises an error that names the layer (instead of torch's
"element 0 of tensors does not require grad", or a silently wrong zero).
"""

from __future__ import annotations

from typing import Any

import torch

__all__ = ["NoDoubleBackward", "first_order_only", "fold_vmap", "transforms_active"]


def transforms_active() -> bool:
    """Whether a ``torch.func`` transform (``grad``, ``vjp``, ``jvp``, ``vmap``) is active."""
    return bool(torch._C._are_functorch_transforms_active())


def fold_vmap(fn: Any, info: Any, in_dims: tuple[Any, ...], *args: Any) -> tuple[Any, Any]:
    """The ``vmap`` rule of a batch-first Function ``fn``: fold, apply, unfold.

    Args:
        fn: the :class:`torch.autograd.Function` (its ``apply`` is called).
        info: ``torch.func``'s ``VmapInfo`` (``batch_size``).
        in_dims: the vmapped dimension of each argument (``None``: not vmapped).
        *args: the Function's arguments; tensors are :math:`(B, \\dots)` per sample.

    Returns:
        The outputs :math:`(V, B, \\dots)` and their ``out_dims`` (all 0).
    """
    V = info.batch_size
    folded = []
    for a, d in zip(args, in_dims, strict=True):
        if isinstance(a, torch.Tensor):
            a = a.unsqueeze(0).expand(V, *a.shape) if d is None else a.movedim(d, 0)
            a = a.reshape(V * a.shape[1], *a.shape[2:])
        folded.append(a)
    out = fn.apply(*folded)
    if isinstance(out, torch.Tensor):
        return out.reshape(V, -1, *out.shape[1:]), 0
    unfolded = tuple(o.reshape(V, -1, *o.shape[1:]) for o in out)
    return unfolded, tuple(0 for _ in unfolded)


class NoDoubleBackward(torch.autograd.Function):
    """Identity on a gradient ``x``; its own backward raises, naming the layer.

    ``anchors`` are the layer's (differentiable) saved inputs: they tie the gradient to the
    graph, so that a second derivative reaches this Function's backward and its error,
    whatever it is taken with respect to.
    """

    generate_vmap_rule = True  # jacrev vmaps the backwards that return it

    @staticmethod
    def forward(x: torch.Tensor, layer: str, *anchors: torch.Tensor) -> torch.Tensor:
        return x.clone()

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple[Any, ...], output: Any) -> None:
        ctx.layer = inputs[1]

    @staticmethod
    def backward(ctx: Any, *_: Any) -> Any:
        raise RuntimeError(
            f"double backward through {ctx.layer} is not supported: its gradient is exact "
            "to first order only (see docs/compile.rst)"
        )


def first_order_only(
    grads: tuple[torch.Tensor | None, ...], layer: str, *anchors: torch.Tensor
) -> tuple[torch.Tensor | None, ...]:
    """``grads`` as they are, or, when the backward is itself recorded
    (``create_graph=True``), each behind a :class:`NoDoubleBackward` that names ``layer``.

    Args:
        grads: the backward's results.
        layer: the name in the error, e.g. ``"render_depth (gradient='warp')"``.
        *anchors: the saved inputs the gradients depend on.

    Returns:
        ``grads``, each wrapped when the graph is recorded.
    """
    if not torch.is_grad_enabled():
        return grads
    tied = [a for a in anchors if a.requires_grad]
    return tuple(None if g is None else NoDoubleBackward.apply(g, layer, *tied) for g in grads)
