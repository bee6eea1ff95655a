"""The matmul bound of a piece of work at its own shapes: every matmul it calls, timed alone.

A large square ``torch.mm`` runs at the machine's best rate; the update's matmuls do not (a
``[8192, 128] × [128, 128]`` product, a 5-wide output layer, an ``8 × 8 × 32`` batch of
attention products). The bound at the update's shapes records every matmul call the work makes
(a :class:`~torch.utils._python_dispatch.TorchDispatchMode` sees the autograd backward's calls
too), then times each distinct call alone, with tensors of the same shapes, strides and dtype,
and sums them: the time the work would take if nothing but its matmuls cost anything.

From the repository root, the bound of a MAAC update (:mod:`benchmarks.update`'s configs) and
its calls, largest first::

    OMP_NUM_THREADS=1 .venv/bin/python -m benchmarks.matmul_bound --config rover_tower

    >>> import torch
    >>> from benchmarks.matmul_bound import record_matmuls, recorded_flops
    >>> lin = torch.nn.Linear(16, 8)
    >>> calls = record_matmuls(lambda: lin(torch.randn(4, 16, requires_grad=True)).sum().backward())
    >>> recorded_flops(calls)  # forward, input gradient, weight gradient: 3 · 2·4·16·8
    3072
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import time

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from benchmarks.update import MATMUL_OPERANDS, matmul_flops


@dataclasses.dataclass(frozen=True)
class TensorArg:
    shape: tuple[int, ...]
    stride: tuple[int, ...]
    dtype: torch.dtype


@dataclasses.dataclass(frozen=True)
class MatmulCall:
    """One distinct matmul call: the op and its arguments (tensors by shape, strides, dtype)."""

    op: torch._ops.OpOverload
    args: tuple
    kwargs: tuple

    @property
    def name(self) -> str:
        return f"aten::{self.op.overloadpacket.__name__}"

    @property
    def operands(self) -> tuple[TensorArg, TensorArg]:
        """The two factors (an ``addmm``'s first argument is the added term)."""
        i = MATMUL_OPERANDS[self.name]
        return self.args[i], self.args[i + 1]

    @property
    def flops(self) -> int:
        return matmul_flops(self.name, [getattr(x, "shape", ()) for x in self.args])

    def describe(self) -> str:
        a, b = self.operands
        return f"{self.name[6:]} {list(a.shape)}×{list(b.shape)}"


def _arg(x):
    if isinstance(x, torch.Tensor):
        return TensorArg(tuple(x.shape), tuple(x.stride()), x.dtype)
    return x


class _Recorder(TorchDispatchMode):
    def __init__(self) -> None:
        super().__init__()
        self.calls: collections.Counter = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if f"aten::{func.overloadpacket.__name__}" in MATMUL_OPERANDS:
            call = MatmulCall(func, tuple(_arg(a) for a in args),
                              tuple(sorted((k, _arg(v)) for k, v in kwargs.items())))  # fmt: skip
            self.calls[call] += 1
        return func(*args, **kwargs)


def record_matmuls(fn) -> collections.Counter:
    """Run ``fn()`` once and count its matmul calls, ``{MatmulCall: times called}``."""
    rec = _Recorder()
    with rec:
        fn()
    return rec.calls


def recorded_flops(calls: collections.Counter) -> int:
    return sum(n * c.flops for c, n in calls.items())


def _materialize(arg, gen: torch.Generator):
    if not isinstance(arg, TensorArg):
        return arg
    # the storage a strided view needs: its last element's offset + 1
    size = 1 + sum((n - 1) * s for n, s in zip(arg.shape, arg.stride) if n > 0)
    storage = torch.randn(max(size, 1), generator=gen).to(arg.dtype)
    return storage.as_strided(arg.shape, arg.stride)


class CallTimer:
    """Times each distinct call of a recording alone; the tensors are built once."""

    def __init__(self, calls: collections.Counter, seed: int = 0) -> None:
        gen = torch.Generator().manual_seed(seed)
        self.calls = calls
        self._inputs = {
            c: ([_materialize(a, gen) for a in c.args],
                {k: _materialize(v, gen) for k, v in c.kwargs})
            for c in calls
        }  # fmt: skip
        for c in calls:  # warm-up: first calls pick kernels and allocate
            self._run(c)

    def _run(self, call: MatmulCall) -> None:
        args, kwargs = self._inputs[call]
        call.op(*args, **kwargs)

    def best_seconds(self, call: MatmulCall, repeats: int) -> float:
        best = float("inf")
        for _ in range(repeats):
            t = time.perf_counter()
            self._run(call)
            best = min(best, time.perf_counter() - t)
        return best

    def bound_seconds(self, repeats: int = 3, exclude=()) -> float:
        """Σ over the calls of (times called) × (the best of ``repeats`` timings alone)."""
        return sum(
            n * self.best_seconds(c, repeats) for c, n in self.calls.items() if c not in exclude
        )

    def rows(self, repeats: int = 5) -> list[dict]:
        """Per distinct call: shapes, count, best ms alone and its GFLOP/s, largest first."""
        out = []
        for c, n in self.calls.items():
            s = self.best_seconds(c, repeats)
            out.append({"call": c.describe(), "count": n, "ms_each": round(s * 1e3, 3),
                        "ms": round(n * s * 1e3, 3),
                        "gflops": round(c.flops / s / 1e9, 1)})  # fmt: skip
        return sorted(out, key=lambda r: -r["ms"])


def attention_product_calls(calls: collections.Counter, batch: int, heads: int) -> set:
    """The attention's logits and weighted sums (and their backward): batched matmuls over
    ``batch · heads`` matrices, i.e. those the cpp route does in its own kernels."""
    return {
        c for c in calls if c.name == "aten::bmm" and c.operands[0].shape[0]
        == batch * heads
    }  # fmt: skip


class UpdateBound:
    """The matmul bound of one piece of work at its own shapes, sampled beside its timings.

    ``run`` does the work once, on today's path (``fused=off``: every matmul an aten call,
    the attention's products included). The bound is the per-agent layers' calls timed alone
    (:meth:`layers_ms`, one sample; take it in turn with the timed work) plus the attention's
    products at the large mm's rate (:meth:`ms`): the cpp route does those in its own
    kernels, and no shape of theirs reaches that rate, so that part is stricter than the rest.

    Args:
        run: a callable doing the work once (warmed up already: lazy modules initialized).
        batch: the batch size of the attention (its products batch ``batch · heads`` matrices).
        heads: the attention heads.
    """

    def __init__(self, run, batch: int, heads: int) -> None:
        self.calls = record_matmuls(run)
        self.products = attention_product_calls(self.calls, batch, heads)
        self.flops = recorded_flops(self.calls)
        self.product_flops = sum(n * c.flops for c, n in self.calls.items() if c in self.products)
        self.timer = CallTimer(self.calls)

    def layers_ms(self, repeats: int = 3) -> float:
        return self.timer.bound_seconds(repeats, exclude=self.products) * 1e3

    def ms(self, layers_ms: float, rate_gflops: float) -> float:
        """The bound, from a (median) :meth:`layers_ms` and the large mm's rate."""
        return layers_ms + self.product_flops / rate_gflops / 1e6


def main(argv=None) -> None:
    from benchmarks.update import (
        CONFIGS,
        HEADS,
        Update,
        add_allocator_argument,
        apply_allocator,
        make_batch,
        matmul_gflops,
    )
    from torchrl_sparse_attn.hardware import machine_line

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", choices=sorted(CONFIGS), default="rover_tower")
    parser.add_argument("--normalizer", default="softmax")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batch", type=int, default=1024)
    add_allocator_argument(parser)
    args = parser.parse_args(argv)
    allocator = apply_allocator(args.allocator)
    torch.set_num_threads(args.threads)
    groups = CONFIGS[args.config]
    data = make_batch(groups, args.batch, torch.Generator().manual_seed(1))
    upd = Update(groups, args.normalizer)
    upd(data)
    bound = UpdateBound(lambda: upd(data), args.batch, HEADS)
    rate = matmul_gflops(args.threads)
    layers = min(bound.layers_ms() for _ in range(5))
    print(f"{machine_line()}, allocator {allocator}")
    at_rate = bound.flops / rate / 1e6
    print(f"{args.config} {args.normalizer}, batch {args.batch}, {args.threads} thread(s): "
          f"{bound.flops / 1e9:.3f} GFLOP in matmuls; bound at the update's shapes "
          f"{bound.ms(layers, rate):.1f} ms (the attention's products at the large mm's rate, "
          f"{rate:.1f} GFLOP/s); at that rate throughout {at_rate:.1f} ms")  # fmt: skip
    print(f"{'ms':>8} {'calls':>5} {'ms each':>8} {'GFLOP/s':>8}  matmul")
    for r in bound.timer.rows(5):
        print(f"{r['ms']:8.2f} {r['count']:5d} {r['ms_each']:8.3f} {r['gflops']:8.1f}  {r['call']}")


if __name__ == "__main__":
    main()
