"""Method options as named types: each built-in method's options are a frozen dataclass
(:class:`MethodOptions`) whose fields are the option names the method declares, with their
defaults; building one checks every value and raises :class:`OptionError`, a ``ValueError``
that names the method and the option (``batched-lns: batch must be an integer >= 1, got 0``).

A field's check is given by :func:`option`; the checks return the value in its normal form
(a Python ``int`` for a numpy integer, a ``float`` for an ``int`` where a number is asked for).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any, ClassVar

import numpy as np


class OptionError(ValueError):
    """A known option with a bad value; the message names the method and the option."""


class BadValue(Exception):
    """Raised by a field's check with what the value must be (``"an integer >= 1"``);
    :class:`MethodOptions` turns it into an :class:`OptionError`."""


Check = Callable[[Any], Any]


def option(default: Any = dataclasses.MISSING, *, check: Check,
           default_factory: Any = dataclasses.MISSING, **metadata: Any) -> Any:
    """A dataclass field of a :class:`MethodOptions` whose values ``check`` validates;
    ``metadata``: further marks a method reads (``solver=True``: passed on to the batched
    solver)."""
    return dataclasses.field(default=default, default_factory=default_factory,
                             metadata={"check": check, **metadata})


@dataclasses.dataclass(frozen=True)
class MethodOptions:
    """Base of the option dataclasses; :attr:`METHOD` names the method in error messages."""

    METHOD: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            check = f.metadata.get("check")
            if check is None:
                continue
            value = getattr(self, f.name)
            try:
                normal = check(value)
            except BadValue as e:
                raise OptionError(f"{self.METHOD}: {f.name} must be {e}, got {_short(value)}") \
                    from None
            if normal is not value:
                object.__setattr__(self, f.name, normal)  # frozen: set once, while building

    @classmethod
    def names(cls) -> frozenset[str]:
        """The option names: the fields."""
        return frozenset(f.name for f in dataclasses.fields(cls))

    @classmethod
    def from_options(cls, options: Mapping[str, Any], **fixed: Any):
        """The options of ``options`` that are fields (``jaxlns.solve`` has warned about the
        others), and ``fixed``."""
        names = cls.names()
        return cls(**{k: v for k, v in options.items() if k in names}, **fixed)


def _short(value: Any) -> str:
    """``repr(value)`` on one line, at most 60 characters."""
    r = " ".join(repr(value).split())
    return r if len(r) <= 60 else r[:57] + "..."


# -- checks ------------------------------------------------------------------------------------
def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _is_number(v: Any) -> bool:
    return (_is_int(v) or isinstance(v, (float, np.floating))) and math.isfinite(v)


def integer(minimum: int | None = None, *, none: bool = False) -> Check:
    """An integer (``>= minimum``); ``None`` too when ``none``."""
    what = "an integer" + (f" >= {minimum}" if minimum is not None else "")
    what += " or None" if none else ""

    def check(v):
        if v is None and none:
            return None
        if not _is_int(v) or (minimum is not None and v < minimum):
            raise BadValue(what)
        return int(v)

    return check


def number(*, gt: float | None = None, ge: float | None = None, le: float | None = None) -> Check:
    """A finite real number, with the bounds given."""
    if gt is not None and le is not None:
        what = f"a number in ({gt:g}, {le:g}]"
    else:
        what = "a number" + (f" > {gt:g}" if gt is not None else "") + (
            f" >= {ge:g}" if ge is not None else "")

    def check(v):
        if not _is_number(v) or (gt is not None and not v > gt) \
                or (ge is not None and not v >= ge) or (le is not None and not v <= le):
            raise BadValue(what)
        return float(v)

    return check


def boolean(*, none: bool = False) -> Check:
    """True or False; ``None`` too when ``none``."""
    what = "True, False or None" if none else "True or False"

    def check(v):
        if v is None and none:
            return None
        if not isinstance(v, (bool, np.bool_)):
            raise BadValue(what)
        return bool(v)

    return check


def text(*choices: str) -> Check:
    """A non-empty string, one of ``choices`` when given."""
    what = "one of " + ", ".join(map(repr, choices)) if choices else "a non-empty string"

    def check(v):
        if not isinstance(v, str) or not v or (choices and v not in choices):
            raise BadValue(what)
        return v

    return check


def mapping(v: Any) -> Any:
    """A dict (of solver parameters)."""
    if not isinstance(v, Mapping):
        raise BadValue("a dict")
    return v


def _array(v: Any, ndim: int, kinds: str) -> np.ndarray | None:
    """``v`` as a non-empty array of ``ndim`` dimensions and a dtype kind in ``kinds`` (float
    entries only when they are integral, where ``kinds`` has no "f"), else None."""
    try:
        a = np.asarray(v)
    except (TypeError, ValueError):
        return None
    if a.ndim != ndim or a.size == 0:
        return None
    if a.dtype.kind in kinds:
        return a
    if a.dtype.kind == "f" and np.all(np.isfinite(a)) and np.all(a == np.round(a)):
        return a
    return None


def _kept(what: str, ndim: int, kinds: str, none: bool) -> Check:
    """A check of an array value that keeps it as given."""
    what += " or None" if none else ""

    def check(v):
        if v is None and none:
            return None
        if _array(v, ndim, kinds) is None:
            raise BadValue(what)
        return v

    return check


def assignment(*, none: bool = False) -> Check:
    """One assignment: a non-empty 1-D sequence of region indices; ``None`` too when ``none``.
    The value is kept as given."""
    return _kept("an assignment (a 1-D sequence of region indices)", 1, "iu", none)


def assignments(v: Any) -> tuple:
    """A sequence of assignments (1-D sequences of region indices), as a tuple."""
    what = "a sequence of assignments (1-D sequences of region indices)"
    if isinstance(v, (str, bytes, Mapping)):
        raise BadValue(what)
    try:
        items = tuple(v)
    except TypeError:
        raise BadValue(what) from None
    if any(_array(a, 1, "iu") is None for a in items):
        raise BadValue(what)
    return items


def route(v: Any) -> tuple | None:
    """A region route: a sequence of region indices (None: no route), as a tuple of ints."""
    what = "a sequence of region indices (a route) or None"
    if v is None:
        return None
    if isinstance(v, (str, bytes, Mapping)):
        raise BadValue(what)
    a = _array(v, 1, "iu")
    if a is None or len(a) == 0:
        raise BadValue(what)
    return tuple(int(x) for x in a)


def region_mask(*, none: bool = False) -> Check:
    """An (n_assign, N) array of the regions each entry may take (bool, or 0/1); ``None`` too
    when ``none``. The value is kept as given."""
    return _kept("an (n_assign, regions) boolean array", 2, "biu", none)


@dataclasses.dataclass(frozen=True)
class SolveRequest:
    """What every method may read. ``options`` holds method-specific keyword arguments (each
    built-in method reads them into its options dataclass, e.g.
    :class:`jaxlns.lns.batched.BatchedLNSOptions`)."""

    time_limit: float = 60.0
    seed: int = 0
    regions: np.ndarray | None = None
    policy: Any = None  # a checkpoint's path or a loaded policy (jaxlns.rl.load_policy)
    progress: bool = False
    options: dict = dataclasses.field(default_factory=dict)
