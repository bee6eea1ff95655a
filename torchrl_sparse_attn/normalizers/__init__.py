"""Attention normalizers: softmax, (γ-)sparsemax and 1.5-entmax, each over one dimension.

Every normalizer maps the scores ``z`` along ``dim`` onto the probability simplex:

* :func:`masked_softmax` -- ``softmax(z)``, dense.
* :func:`gamma_sparsemax` -- ``sparsemax(z / gamma)``, the Euclidean projection of ``z / gamma``
  onto the simplex (Martins & Astudillo, 2016; the SparseMAAC critic).  Smaller ``gamma`` is
  sparser: the output is one-hot once ``gamma`` is at most the gap between the two largest
  scores.  :func:`sparsemax` is the ``gamma = 1`` case.
* :func:`entmax15` -- 1.5-entmax (Peters, Niculae & Martins, 2019),
  ``p_i = [z_i / 2 - tau]_+ ** 2`` with ``tau`` chosen so that ``sum(p) = 1``.

Conventions shared by all of them:

* ``mask`` (boolean, broadcastable to ``z``; True = may be attended) and ``-inf`` scores both
  mean "not attendable": such entries get exactly 0 and a zero gradient.  A row with nothing
  attendable returns all zeros (never NaN) with a zero gradient.
* NaN or ``+inf`` in an attendable entry, and a ``gamma`` that is not a finite positive number,
  raise :class:`ValueError`.  These checks read tensor values, which a ``torch.vmap`` batch
  cannot do from Python; they therefore live inside the custom ``autograd.Function`` forward,
  which (thanks to an explicit ``vmap`` rule that forwards the physical batch to the same
  Function) always runs on plain tensors.  So the checks also hold inside ``torch.vmap`` and
  ``torch.func`` transforms.
* ``float64`` is computed in ``float64``; ``float32``, ``bfloat16`` and ``float16`` in
  ``float32``; the result has the input dtype.
* Gradients are closed form (no autograd through a sort or an iteration).  The Jacobians
  are symmetric: ``(diag(s) - s s^T / |s|) / gamma`` for γ-sparsemax (``s`` = support
  indicator) and ``diag(r) - r r^T / sum(r)`` with ``r = sqrt(p)`` for 1.5-entmax.  Forward-mode
  (``torch.func.jvp``/``jacfwd``) is implemented too.

None of them sorts on the paths the critic takes.  γ-sparsemax finds ``tau`` by Michelot's
support-shrinking iteration (Newton's method on the piecewise-linear ``f(tau) = sum(max(u -
tau, 0)) - 1`` started below the root), which reaches the exact root in at most ``K`` steps
per row and usually in one or two.  A row stops when its support did not change in the last
step: the ``tau`` just computed is then the exact closed form ``(sum_{support} u - 1) /
|support|``, and it is never touched again, so a row's result does not depend on the other
rows of the batch.  Rows still moving are gathered into a smaller matrix, so late steps cost
little.  1.5-entmax searches ``tau`` the same way for ``f(tau) = sum(max(x - tau, 0) ** 2) - 1``
(Newton's steps from below, then closed forms on the current support, alternating around the
root) and stops when a closed form's support has the size it was computed from: ``tau`` is
then the exact closed form on the final support, as in Peters et al.'s sort-based algorithm
(kept for rows of fewer than 6 entries and as a fallback).  For the critic's short rows (``K =
N - 1``) these are a handful of elementwise passes; ``torch.sort`` on CPU is several times
slower than ``torch.softmax`` at these shapes.  Long rows (``K >= 16``: ``N = 32`` agents) are
processed in cache-sized chunks, with row maxima from folded halves (``amax`` over a row of 31
floats is slow on CPU), and their backward runs on the fused softmax-backward kernel
(``J g = c q (g - sum(q g))`` for a distribution ``q`` kept from the forward); softmax itself
is ``torch.softmax`` there, with one sum over its output to detect bad and all-masked rows.

Config names map to normalizers through one registry: :func:`register_normalizer` declares a
name, its function and the keyword arguments it takes (with defaults and a validator);
:func:`make_normalizer` builds one from a name and options, :func:`normalizer_spec` and
:func:`normalizer_names` read the registry.  The three above are registered in
:mod:`.registry` as ``"softmax"``, ``"sparsemax"`` (with ``gamma``) and ``"entmax15"``.

One module per normalizer (:mod:`._sparsemax`, :mod:`._entmax`, :mod:`._softmax`), each a
subclass of the ``autograd.Function`` scaffolding in :mod:`._function` (backward, jvp and the
vmap rule) on the checks and row reductions of :mod:`._common`.
"""

from ._entmax import entmax15
from ._softmax import masked_softmax
from ._sparsemax import gamma_sparsemax, sparsemax
from .registry import (
    NormalizerSpec,
    make_normalizer,
    normalizer_names,
    normalizer_spec,
    register_normalizer,
    unregister_normalizer,
)

__all__ = [
    "gamma_sparsemax",
    "sparsemax",
    "entmax15",
    "masked_softmax",
    "make_normalizer",
    "NormalizerSpec",
    "register_normalizer",
    "unregister_normalizer",
    "normalizer_spec",
    "normalizer_names",
]
