"""The ``autograd.Function`` scaffolding every normalizer subclasses (:class:`_SimplexFn`)."""

from __future__ import annotations

import torch

from ._common import (
    _check_gamma_tensor,
    _compute_dtype,
    _transforms_active,
    _vmap_move,
)

_AUX = "_simplex_fn_aux"  # attribute carrying forward's by-products to setup_context


class _SimplexFn(torch.autograd.Function):
    """A normalizer along one dimension as an ``autograd.Function``; one subclass per normalizer.

    ``apply(z, gamma, dim, name)``: ``gamma`` is ``None`` for a normalizer without a temperature,
    a float, or a tensor (one value per row, differentiable); ``dim`` is negative; ``name``
    prefixes the error messages.  This class owns what all of them share: the compute dtype
    (:func:`_compute_dtype`), saving ``p`` (and a tensor ``gamma``), backward (with
    ``dL/dgamma`` for a tensor ``gamma``), forward-mode ``jvp``, and the ``vmap`` rule, which
    hands the physical batch to the same Function so that ``forward`` and its value checks
    always see plain tensors.

    A subclass supplies its math, everything in the compute dtype (``pc`` is the saved output):

    * ``_forward(z, gamma, dim, name) -> p``, or ``(p, aux)`` with ``aux`` a tuple of tensors
      that the forward computed anyway and the backward can use instead of recomputing them
      from ``p`` (a support indicator, ``sqrt(p)``); they are saved with ``p``.
    * ``_jvp(pc, v, gamma, dim) -> J v``, out of place.  The Jacobians are symmetric, so by
      default it is the backward ``J^T g`` too.
    * Optionally ``_vjp(pc, g, gamma, dim)``: the backward inside functorch transforms (a
      vmapped backward: jacrev, vmap of grad), where ``out=`` has no batching rule and an
      in-place op fails when its target is less batched than its operand, and in a double
      backward (``create_graph=True``).  Default ``_jvp``.
    * Optionally ``_vjp_inplace(pc, g, gamma, dim)``: the backward everywhere else, free to
      work in place on its own temporaries (never on ``pc`` or ``g``).  Default ``_vjp``.
    * With an ``aux``: ``_vjp_aux(pc, g, gamma, dim, aux)``, the backward outside functorch
      transforms when the forward left an ``aux`` (free to work in place like
      ``_vjp_inplace``).  Inside transforms only the plain tensors of the outermost level
      see it, so the hooks above must not need it.
    * With a tensor ``gamma``: ``_gamma_vjp(pc, g, gamma, dim)``, ``dL/dgamma`` per row, and
      ``_gamma_jvp(out, pc, gamma, gamma_t, dim)``, ``out`` plus gamma's tangent.

    ``forward``, ``backward``, ``jvp`` and ``vmap`` are classmethods (as in the ``entmax``
    package's bisection Functions) so that they reach the subclass's hooks; torch calls them
    through the class, exactly like the usual staticmethods.  ``aux`` travels from
    ``forward`` to ``setup_context`` as an attribute of the output, which torch hands from
    one to the other unchanged (setup_context runs right after forward, with or without
    grad mode) and which ``setup_context`` removes again.
    """

    @staticmethod
    def _forward(z, gamma, dim, name):
        raise NotImplementedError

    @staticmethod
    def _jvp(pc, v, gamma, dim):
        raise NotImplementedError

    @classmethod
    def _vjp(cls, pc, g, gamma, dim):
        return cls._jvp(pc, g, gamma, dim)

    @classmethod
    def _vjp_inplace(cls, pc, g, gamma, dim):
        return cls._vjp(pc, g, gamma, dim)

    @staticmethod
    def _vjp_aux(pc, g, gamma, dim, aux):
        raise NotImplementedError

    @staticmethod
    def _gamma_vjp(pc, g, gamma, dim):
        raise NotImplementedError

    @staticmethod
    def _gamma_jvp(out, pc, gamma, gamma_t, dim):
        raise NotImplementedError

    @classmethod
    def forward(cls, z, gamma, dim, name):
        cdt = _compute_dtype(z.dtype)
        if isinstance(gamma, torch.Tensor):
            _check_gamma_tensor(gamma, z, dim, name)
            gamma = gamma.to(cdt)
        out = cls._forward(z.to(cdt), gamma, dim, name)
        aux = None
        if isinstance(out, tuple):
            out, aux = out
        p = out.to(z.dtype)
        if aux is not None:
            setattr(p, _AUX, aux)
        return p

    @staticmethod
    def setup_context(ctx, inputs, output):
        _, gamma, dim, _ = inputs
        aux = getattr(output, _AUX, None) or ()
        if aux:
            delattr(output, _AUX)
        ctx.dim = dim
        ctx.gamma_is_tensor = isinstance(gamma, torch.Tensor)
        if ctx.gamma_is_tensor:
            ctx.gamma_shape = gamma.shape
            ctx.gamma_dtype = gamma.dtype
            ctx.save_for_backward(output, gamma, *aux)
            ctx.save_for_forward(output, gamma)
        else:
            ctx.gamma = gamma
            ctx.save_for_backward(output, *aux)
            ctx.save_for_forward(output)

    @staticmethod
    def _saved(ctx):
        """``(p, gamma)`` in the compute dtype, ``p``'s own dtype, and the saved ``aux``."""
        saved = ctx.saved_tensors
        n = 1 + ctx.gamma_is_tensor
        p, gamma = saved[0], saved[1] if ctx.gamma_is_tensor else ctx.gamma
        aux = tuple(saved[n:]) or None
        cdt = _compute_dtype(p.dtype)
        if isinstance(gamma, torch.Tensor):
            gamma = gamma.to(cdt)
        return p.to(cdt), gamma, p.dtype, aux

    @classmethod
    def backward(cls, ctx, grad):
        pc, gamma, dtype, aux = cls._saved(ctx)
        g = grad.to(pc.dtype)
        dz = dgamma = None
        if ctx.needs_input_grad[0]:
            if _transforms_active() or torch.is_grad_enabled():
                # A vmapped backward, or a double backward (create_graph=True): out of place,
                # and through p (aux carries no graph).
                dz = cls._vjp(pc, g, gamma, ctx.dim)
            elif aux is not None:
                dz = cls._vjp_aux(pc, g, gamma, ctx.dim, aux)
            else:
                dz = cls._vjp_inplace(pc, g, gamma, ctx.dim)
            dz = dz.to(dtype)
        if ctx.needs_input_grad[1]:
            per_row = cls._gamma_vjp(pc, g, gamma, ctx.dim)
            dgamma = per_row.sum_to_size(ctx.gamma_shape).to(ctx.gamma_dtype)
        return dz, dgamma, None, None

    @classmethod
    def jvp(cls, ctx, z_t, gamma_t, _dim_t, _name_t):
        pc, gamma, dtype, _ = cls._saved(ctx)  # saved for forward: p (and gamma), no aux
        if z_t is None:
            out = torch.zeros_like(pc)
        else:
            out = cls._jvp(pc, z_t.to(pc.dtype), gamma, ctx.dim)
        if gamma_t is not None and ctx.gamma_is_tensor:
            out = cls._gamma_jvp(out, pc, gamma, gamma_t.to(pc.dtype), ctx.dim)
        return out.to(dtype)

    @classmethod
    def vmap(cls, info, in_dims, z, gamma, dim, name):
        z, gamma = _vmap_move(info, in_dims, z, gamma)
        return cls.apply(z, gamma, dim, name), 0
