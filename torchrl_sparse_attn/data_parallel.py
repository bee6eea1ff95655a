"""Data-parallel MAAC updates: the gradients averaged over learner processes before MAAC's clips.

:class:`GradientAverage` is what :class:`~torchrl_sparse_attn.MAACUpdater` calls as its
``grad_sync`` after each backward pass of an update (the critic's, the policies', a learned
temperature's), before the ``1/N`` scaling and the clips: one ``all_reduce`` of all those
gradients flattened into one buffer, divided by the number of learners
(``torch.distributed``; gloo on CPUs). ``W`` learners each updating on its own ``B / W``
samples then take the step of one learner on all ``B`` (every term of MAAC's losses is a mean
over the batch, and the clips see the averaged gradient), on two conditions that the tests make
explicit:

* nothing may couple the samples of a batch: MAAC's input BatchNorm (``input_norm=True``)
  normalizes each learner's samples with their own mean and variance, and the half-batch
  gradients then differ from the full batch's (by about 10% on a small critic): train
  data-parallel with ``input_norm=False``;
* the actions the losses sample must be those the full batch would draw: each learner draws
  them with its own generator, so the steps agree in expectation, and exactly only where the
  draws do (the tests draw greedily).

TorchRL's own data-parallel learners (``Trainer(learner_backend="ray")``) cannot run MAAC's
trainer (see ``tests/test_data_parallel.py``); this is the piece of them MAAC's update needs.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
import torch.distributed as dist

__all__ = ["GradientAverage"]


class GradientAverage:
    """Averages the gradients of some parameters over the processes of a group, in place.

    Args:
        group (ProcessGroup, optional): the learners; the default process group when
            ``None``.

    A parameter without a gradient contributes zeros (and gets the average), so learners
    whose batches reach different parameters stay in step.

    Example:
        >>> import os, tempfile
        >>> import torch.distributed as dist
        >>> store = dist.FileStore(os.path.join(tempfile.mkdtemp(), "store"), 1)
        >>> dist.init_process_group("gloo", store=store, rank=0, world_size=1)
        >>> w = torch.nn.Parameter(torch.ones(2))
        >>> w.grad = torch.tensor([2.0, 4.0])
        >>> GradientAverage()([w])
        >>> w.grad
        tensor([2., 4.])
        >>> dist.destroy_process_group()
    """

    def __init__(self, group=None) -> None:
        self.group = group

    def __call__(self, params: Iterable[torch.Tensor]) -> None:
        params = [p for p in params if p.requires_grad]
        if not params:
            return
        if not dist.is_initialized():
            raise RuntimeError(
                "GradientAverage needs torch.distributed initialized "
                "(torch.distributed.init_process_group) in every learner"
            )
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        dtypes = {g.dtype for g in grads}
        if len(dtypes) > 1:
            raise ValueError(f"gradients of one dtype expected, got {sorted(map(str, dtypes))}")
        flat = torch.cat([g.reshape(-1) for g in grads])
        dist.all_reduce(flat, op=dist.ReduceOp.SUM, group=self.group)
        flat.div_(dist.get_world_size(self.group))
        offset = 0
        for p, g in zip(params, grads):
            n = g.numel()
            p.grad = flat[offset : offset + n].view_as(g).clone()
            offset += n
