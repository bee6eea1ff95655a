"""The normalizer registry: config names, their functions and options."""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Callable, Mapping, Optional

import torch

from ._common import (
    GammaLike,
    _check_gamma_float,
)
from ._entmax import (
    entmax15,
)
from ._softmax import (
    masked_softmax,
)
from ._sparsemax import (
    gamma_sparsemax,
)


@dataclass(frozen=True)
class NormalizerSpec:
    """A registered normalizer: what a config name stands for and which options it takes.

    Attributes:
        name: The config name (lower case), e.g. ``"sparsemax"``.
        fn: The normalizer, called as ``fn(z, dim=dim, mask=mask, **params)``.
        params: The keyword arguments it takes, each mapped to its default value (read-only),
            e.g. ``{"gamma": 1.0}`` for ``"sparsemax"`` and ``{}`` for ``"softmax"``.
        check: ``None``, or a function that takes the full params dict (defaults filled in)
            and returns it validated and normalized; it raises :class:`ValueError` naming the
            bad parameter, its value and what was expected.
        description: One line for listings.
        capturable: It runs inside a CUDA graph capture (no host syncs, a fixed amount of work
            per call), so the update can be captured (``cuda_graph=True``).

    Example:
        >>> spec = normalizer_spec("sparsemax")
        >>> spec.name, spec.fn.__name__, dict(spec.params)
        ('sparsemax', 'gamma_sparsemax', {'gamma': 1.0})
        >>> spec.check({"gamma": 2})
        {'gamma': 2.0}
        >>> dict(normalizer_spec("softmax").params)
        {}
    """

    name: str
    fn: Callable[..., torch.Tensor]
    params: Mapping[str, Any] = field(default_factory=dict)
    check: Optional[Callable[[dict], dict]] = None
    description: str = ""
    capturable: bool = False

    def __post_init__(self):
        object.__setattr__(self, "params", MappingProxyType(dict(self.params)))


_REGISTRY: dict[str, NormalizerSpec] = {}

# Keyword names a normalizer's params may not use: ``fn`` is called as fn(z, dim=, mask=).
_RESERVED = ("z", "dim", "mask")


def _valid_names() -> str:
    return ", ".join(repr(n) for n in _REGISTRY)


def _key(name: Any) -> str:
    if not isinstance(name, str):
        raise ValueError(
            f"normalizer name must be a string; valid names: {_valid_names()}; got {name!r}"
        )
    return name.strip().lower()


def _run_check(spec: NormalizerSpec, params: dict) -> dict:
    if spec.check is None:
        return params
    checked = spec.check(dict(params))
    if not isinstance(checked, Mapping):
        raise TypeError(
            f"the check of normalizer {spec.name!r} must return the params dict, got "
            f"{type(checked).__name__}"
        )
    return dict(checked)


def register_normalizer(
    name: str,
    fn: Callable[..., torch.Tensor],
    *,
    params: Optional[Mapping[str, Any]] = None,
    check: Optional[Callable[[dict], dict]] = None,
    description: str = "",
    overwrite: bool = False,
    capturable: bool = False,
) -> NormalizerSpec:
    """Register ``fn`` under a config name, for :func:`make_normalizer` and the configs.

    ``fn(z, dim=-1, mask=None, **params)`` must map the scores ``z`` along ``dim`` onto the
    simplex and follow the module's conventions: ``mask`` (bool, broadcastable, True = may be
    attended) and ``-inf`` scores give exactly 0 with a zero gradient, a fully masked row gives
    zeros, and the result has the shape and dtype of ``z``.

    Args:
        name: Config name; stripped and lower-cased.
        fn: The normalizer.  It must accept ``dim``, ``mask`` and every key of ``params`` as
            keyword arguments.
        params: Keyword arguments ``fn`` takes from the config, each with its default value
            (e.g. ``{"gamma": 1.0}``); none by default.  ``z``, ``dim`` and ``mask`` are taken.
        check: Optional validator: takes the params dict (defaults filled in) and returns it,
            normalized; raises :class:`ValueError` naming the bad parameter, its value and what
            was expected.  The defaults must pass it (checked here).
        description: One line for listings.
        overwrite: Replace an existing registration of ``name`` (keeping its place in
            :func:`normalizer_names`) instead of raising.
        capturable: See :class:`NormalizerSpec`; defaults to ``False``.

    Returns:
        The stored :class:`NormalizerSpec`.

    Raises:
        ValueError: ``name`` is empty or already registered (without ``overwrite``), a
            ``params`` key is reserved or not an identifier, or the defaults fail ``check``.
        TypeError: ``fn`` or ``check`` is not callable, or ``fn`` does not take the keywords.

    Example:
        >>> import torch
        >>> def tempered_softmax(z, dim=-1, mask=None, temperature=1.0):
        ...     return masked_softmax(z / temperature, dim=dim, mask=mask)
        >>> spec = register_normalizer("tempered", tempered_softmax, params={"temperature": 1.0})
        >>> "tempered" in normalizer_names()
        True
        >>> f = make_normalizer("tempered", temperature=2.0)
        >>> f
        make_normalizer('tempered', temperature=2.0)
        >>> f(torch.tensor([2.0, 0.0]))
        tensor([0.7311, 0.2689])
        >>> _ = unregister_normalizer("tempered")
    """
    key = _key(name)
    if not key:
        raise ValueError(f"register_normalizer: name must not be empty, got {name!r}")
    if not callable(fn):
        raise TypeError(f"register_normalizer({key!r}): fn must be callable, got {fn!r}")
    if check is not None and not callable(check):
        raise TypeError(f"register_normalizer({key!r}): check must be callable, got {check!r}")
    params = dict(params or {})
    for param in params:
        if not isinstance(param, str) or not param.isidentifier() or param in _RESERVED:
            raise ValueError(
                f"register_normalizer({key!r}): parameter name {param!r} must be an identifier "
                f"other than {', '.join(_RESERVED)}"
            )
    try:
        signature = inspect.signature(fn)
    except (TypeError, ValueError):  # some builtins have none; they are called as they are
        signature = None
    if signature is not None:
        try:
            signature.bind(None, dim=-1, mask=None, **params)
        except TypeError as err:
            takes = ", ".join(["dim", "mask", *params])
            raise TypeError(
                f"register_normalizer({key!r}): fn must take (z, {takes}) as keyword "
                f"arguments: {err}"
            ) from None
    if key in _REGISTRY and not overwrite:
        raise ValueError(
            f"normalizer {key!r} is already registered (pass overwrite=True to replace it)"
        )
    spec = NormalizerSpec(key, fn, params, check, description, bool(capturable))
    _run_check(spec, params)  # the defaults must be valid
    _REGISTRY[key] = spec
    return spec


def unregister_normalizer(name: str) -> NormalizerSpec:
    """Remove a registered normalizer (for tests and plugins); returns its spec.

    Args:
        name: A registered name (case-insensitive).

    Returns:
        The removed :class:`NormalizerSpec`; ``register_normalizer(**vars(spec))`` would put it
        back (at the end of :func:`normalizer_names`).

    Raises:
        ValueError: ``name`` is not registered (the message lists the valid names).

    Example:
        >>> spec = register_normalizer("plain", masked_softmax)
        >>> unregister_normalizer("Plain") is spec
        True
        >>> "plain" in normalizer_names()
        False
    """
    return _REGISTRY.pop(normalizer_spec(name).name)


def normalizer_spec(name: str) -> NormalizerSpec:
    """The :class:`NormalizerSpec` registered under ``name``.

    Args:
        name: A registered name (case-insensitive, surrounding spaces ignored).

    Returns:
        Its spec; ``normalizer_spec(name).params`` tells which keyword arguments (e.g.
        ``gamma``) the normalizer takes.

    Raises:
        ValueError: ``name`` is not a string or not registered (the message lists the valid
            names).

    Example:
        >>> normalizer_spec(" SparseMax ").name
        'sparsemax'
        >>> "gamma" in normalizer_spec("entmax15").params
        False
    """
    key = _key(name)
    if key not in _REGISTRY:
        raise ValueError(f"unknown normalizer {name!r}; valid names: {_valid_names()}")
    return _REGISTRY[key]


def normalizer_names() -> tuple[str, ...]:
    """The registered normalizer names, in registration order (the built-ins first).

    Returns:
        A tuple of names, e.g. ``('softmax', 'sparsemax', 'entmax15')``.

    Example:
        >>> normalizer_names()[:3]
        ('softmax', 'sparsemax', 'entmax15')
    """
    return tuple(_REGISTRY)


class _Normalizer:
    """A named normalizer ``(z, dim=-1, mask=None) -> p`` as returned by :func:`make_normalizer`."""

    def __init__(self, name: str, fn: Callable, params: Optional[Mapping[str, Any]] = None):
        self.name = name
        self.params = dict(params or {})
        self._fn = fn

    @property
    def gamma(self) -> Optional[GammaLike]:
        """The ``gamma`` parameter, or ``None`` for a normalizer without one."""
        return self.params.get("gamma")

    def __call__(
        self, z: torch.Tensor, dim: int = -1, mask: Optional[torch.Tensor] = None, **params
    ) -> torch.Tensor:
        """Normalize ``z``; ``params`` override the bound ones for this call (e.g. a ``gamma``
        that changes over training), and must be parameters the normalizer declares."""
        if params:
            unknown = sorted(set(params) - set(self.params))
            if unknown:
                raise TypeError(
                    f"normalizer {self.name!r} takes no parameter(s) {unknown}; "
                    f"it takes {sorted(self.params)}"
                )
            return self._fn(z, dim=dim, mask=mask, **{**self.params, **params})
        return self._fn(z, dim=dim, mask=mask, **self.params)

    def __repr__(self) -> str:
        args = [repr(self.name)]
        for key, value in self.params.items():
            shown = "<tensor>" if isinstance(value, torch.Tensor) else repr(value)
            args.append(f"{key}={shown}")
        return f"make_normalizer({', '.join(args)})"


def make_normalizer(name: str, **kwargs) -> Callable[..., torch.Tensor]:
    """Build a normalizer ``f(z, dim=-1, mask=None)`` from a registered config name.

    Args:
        name: A name from :func:`normalizer_names`, case-insensitive: built in are
            ``"softmax"`` (MAAC), ``"sparsemax"`` (SparseMAAC; takes ``gamma``, default 1.0)
            and ``"entmax15"``.
        **kwargs: The normalizer's parameters (``normalizer_spec(name).params``, which also
            gives the defaults for those left out), e.g. ``gamma`` for ``"sparsemax"``: a
            positive finite float or a tensor (see :func:`gamma_sparsemax`).

    Returns:
        A callable ``f(z, dim=-1, mask=None) -> torch.Tensor``, with attributes ``name``,
        ``params`` (the checked parameters, defaults included) and ``gamma`` (``None`` for a
        normalizer without one).

    Raises:
        ValueError: Unknown ``name`` (the message lists the valid names) or a parameter
            rejected by the normalizer's check (e.g. ``gamma`` not finite or not > 0).
        TypeError: A keyword argument the chosen normalizer does not take, or a parameter of
            the wrong type.

    Example:
        >>> import torch
        >>> f = make_normalizer("sparsemax", gamma=0.5)
        >>> f
        make_normalizer('sparsemax', gamma=0.5)
        >>> f(torch.tensor([1.0, 0.8, -1.0]))
        tensor([0.7000, 0.3000, 0.0000])
        >>> make_normalizer("softmax")(torch.zeros(4))
        tensor([0.2500, 0.2500, 0.2500, 0.2500])
        >>> make_normalizer("sparsemax").params, make_normalizer("entmax15").gamma is None
        ({'gamma': 1.0}, True)
    """
    spec = normalizer_spec(name)
    unknown = sorted(set(kwargs) - set(spec.params))
    if unknown:
        takes = ", ".join(spec.params) if spec.params else "no keyword arguments"
        raise TypeError(
            f"normalizer {spec.name!r} got unexpected keyword argument(s) {', '.join(unknown)}; "
            f"it takes {takes}"
        )
    params = _run_check(spec, {**spec.params, **kwargs})
    return _Normalizer(spec.name, spec.fn, params)


def _check_sparsemax_params(params: dict) -> dict:
    gamma = params["gamma"]
    if not isinstance(gamma, torch.Tensor):
        # A tensor gamma is checked where it is used (its values may change, e.g. learnable).
        gamma = _check_gamma_float(gamma, "normalizer 'sparsemax'")
    return {**params, "gamma": gamma}


register_normalizer(
    "softmax", masked_softmax, description="MAAC: dense softmax attention", capturable=True
)
register_normalizer(
    "sparsemax",
    gamma_sparsemax,
    params={"gamma": 1.0},
    check=_check_sparsemax_params,
    description="SparseMAAC: γ-sparsemax, sparsemax(z / gamma); smaller gamma is sparser",
)
register_normalizer("entmax15", entmax15, description="1.5-entmax (Peters et al., 2019)")
