"""The evaluator registry: method name -> options (a validated dataclass) -> evaluate.

Each module of this package defines one evaluator and registers it with :func:`register`::

    @dataclass(frozen=True)
    class FooOptions(MethodOptions):
        size: int = 32
        def __post_init__(self): ...            # validate / normalise (object.__setattr__)

    def evaluate(x, options) -> Distribution:   # x: an UncertainValue
        ...                                     # result stamped with a Provenance

    register(Method("name", FooOptions, evaluate, rank=3, summary="..."))

Every module here is imported (and so registered) when the package is, so adding an evaluator is
adding ONE module to this package: ``core.evaluate``, ``core.METHODS``, :func:`method_names`,
:func:`options_for` and every CLI, the twin, the monitor and compare pick it up. ``rank`` orders
:func:`method_names` (exact, ttr, mc, qmc). A keyword shared by several methods (``seed``, ``chunk``)
has one default. Options objects are immutable and shared per keyword set (:func:`options_for`);
``core.evaluate_with(x, options)`` evaluates with options built once (the twin, per tick).

The result of an evaluation carries a :class:`~..result.Provenance`: the method that actually
produced it, the method requested, the validated options, the error estimate and, for a
fallback, why.
"""
from __future__ import annotations

import dataclasses
import importlib
import pkgutil
from dataclasses import dataclass
from typing import Callable, Mapping


class MethodOptions:
    """Base of the per-method options dataclasses (frozen; validated in ``__post_init__``)."""

    @classmethod
    def field_names(cls) -> tuple:
        names = _FIELD_NAMES.get(cls)
        if names is None:
            names = _FIELD_NAMES[cls] = tuple(f.name for f in dataclasses.fields(cls))
        return names

    @classmethod
    def defaults(cls) -> dict:
        return {f.name: f.default for f in dataclasses.fields(cls)}

    @classmethod
    def from_params(cls, params: Mapping):
        """Options from a parameter mapping (e.g. a scenario's ``uq_monitor`` section): the
        entries naming a field of this method, converted to the type of the field's default
        (int / float / str); other entries (``method``, ``window``, ...) are ignored."""
        kw = {}
        for f in dataclasses.fields(cls):
            if f.name in params:
                v = params[f.name]
                d = f.default
                if v is not None and d is not None and type(d) in (int, float, str) and \
                        not isinstance(v, bool):
                    v = type(d)(v)
                kw[f.name] = v
        return cls(**kw)

    def params(self) -> dict:
        """The options as keyword arguments of ``core.evaluate``."""
        return {k: getattr(self, k) for k in self.field_names()}

    def reseeded(self, offset: int):
        """The same options with ``seed + offset`` for a method whose numbers depend on its seed
        (itself otherwise; a method module overrides this when the seed only sometimes matters)."""
        if "seed" not in self.field_names() or offset == 0:
            return self
        return dataclasses.replace(self, seed=self.seed + int(offset))


_FIELD_NAMES: dict = {}


@dataclass(frozen=True)
class Method:
    name: str
    options: type                 # a frozen MethodOptions dataclass
    evaluate: Callable            # (UncertainValue, options) -> Distribution with a Provenance
    rank: int = 100               # position in method_names()
    summary: str = ""             # one line for help texts


_REGISTRY: dict = {}
_BY_OPTIONS: dict = {}      # options class -> Method
_CACHE: dict = {}           # method_names(), option_names() (cleared by register)


def register(method: Method) -> Method:
    if method.name in _REGISTRY:
        raise ValueError(f"method {method.name!r} is registered twice")
    for other in _REGISTRY.values():   # a keyword of core.evaluate has one default for all methods
        od = other.options.defaults()
        for k, v in method.options.defaults().items():
            if k in od and od[k] != v:
                raise ValueError(f"method {method.name!r}: option {k!r} default {v!r} differs from "
                                 f"method {other.name!r}'s {od[k]!r}")
    _REGISTRY[method.name] = method
    _BY_OPTIONS[method.options] = method
    _CACHE.clear()
    _OPTIONS_CACHE.clear()
    return method


def unregister(name: str) -> None:
    """Remove a method (tests of the registry)."""
    m = _REGISTRY.pop(name)
    _BY_OPTIONS.pop(m.options, None)
    _CACHE.clear()
    _OPTIONS_CACHE.clear()


def method_names() -> tuple:
    """The registered method names, in rank order: ('exact', 'ttr', 'mc', 'qmc')."""
    names = _CACHE.get("names")
    if names is None:
        names = _CACHE["names"] = tuple(
            m.name for m in sorted(_REGISTRY.values(), key=lambda m: (m.rank, m.name)))
    return names


def get(name: str) -> Method:
    m = _REGISTRY.get(name)
    if m is None:
        raise ValueError(f"evaluate: unknown method={name!r}; choose one of {method_names()}")
    return m


def option_names() -> tuple:
    """Every option name of every method (the keywords of ``core.evaluate`` after ``method``)."""
    out = _CACHE.get("options")
    if out is None:
        out = []
        for name in method_names():
            for k in _REGISTRY[name].options.field_names():
                if k not in out:
                    out.append(k)
        out = _CACHE["options"] = tuple(out)
    return out


def method_of(options) -> Method:
    """The registered method an options object belongs to."""
    m = _BY_OPTIONS.get(type(options))
    if m is None:
        raise TypeError(f"not the options of a registered method: {options!r}")
    return m


def option_defaults() -> dict:
    """option name -> its default (the same for every method that has it)."""
    out = {}
    for name in method_names():
        out.update(_REGISTRY[name].options.defaults())
    return out


def default(method: str, option: str):
    """The default of one option of one method (for help texts and parameter declarations)."""
    return get(method).options.defaults()[option]


def options_for(method: str, **kwargs):
    """The validated options of ``method`` from ``core.evaluate``-style keyword arguments.

    Keywords of other methods are ignored (``evaluate(x, "exact", size=8)`` is valid, as it always
    was); a keyword no method knows is a TypeError."""
    try:    # options are immutable: the same keywords give the same (shared) options object
        key = (method,) + tuple((k, type(v), v) for k, v in kwargs.items())
        hit = _OPTIONS_CACHE.get(key)
    except TypeError:   # an unhashable value: validated below, not cached
        key = hit = None
    if hit is not None:
        return hit
    m = get(method)
    known = option_names()
    for k in kwargs:
        if k not in known:
            raise TypeError(f"evaluate() got an unexpected keyword argument {k!r}")
    mine = m.options.field_names()
    opts = m.options(**{k: v for k, v in kwargs.items() if k in mine})
    if key is not None:
        if len(_OPTIONS_CACHE) >= 256:
            _OPTIONS_CACHE.clear()
        _OPTIONS_CACHE[key] = opts
    return opts


_OPTIONS_CACHE: dict = {}


def _load():
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda i: i.name):
        if not info.name.startswith("_"):   # helpers, not methods
            importlib.import_module(f"{__name__}.{info.name}")


_load()
