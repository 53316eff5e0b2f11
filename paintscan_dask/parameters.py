"""What each stage parameter may be: one checker for every stage, run when a workflow is loaded.

A stage declares its parameters as ``{name: spec}``; ``check`` fills in the stage's defaults,
refuses an unknown name or a value its spec does not allow, and returns the values the stage
runs with (ints as ``int``, numbers as ``float``). These normalised values are also what the
pipeline records as part of the stage's identity, so ``overlap: 128`` and no ``overlap`` at
all (its default) are the same run.

Examples
--------
>>> spec = Integer(minimum=1)
>>> spec.check(4)
4
>>> spec.check(0)
Traceback (most recent call last):
...
ValueError: a whole number >= 1
>>> Choice("linear", "cubic").check("cubicc")
Traceback (most recent call last):
...
ValueError: one of 'linear', 'cubic'
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass

from paintscan_dask.errors import ChoiceError, PaintscanError


def check_choice(what: str, value, choices):
    """``value`` if it is one of ``choices``, else a ``ChoiceError`` naming what is allowed.

    >>> check_choice("kernel", "cubicc", ("linear", "cubic"))
    Traceback (most recent call last):
    ...
    paintscan_dask.errors.ChoiceError: kernel 'cubicc': choose one of 'linear', 'cubic'
    """
    if value not in choices:
        raise ChoiceError(f"{what} {value!r}: choose one of {', '.join(map(repr, choices))}")
    return value


@dataclass(frozen=True)
class Integer:
    """A whole number within ``[minimum, maximum]``; ``None`` too when ``optional``."""

    minimum: int | None = None
    maximum: int | None = None
    optional: bool = False
    even: bool = False

    def describe(self) -> str:
        text = "an even whole number" if self.even else "a whole number"
        text += _bounds(self.minimum, self.maximum)
        return text + (", or null" if self.optional else "")

    def check(self, value):
        if value is None and self.optional:
            return None
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if (isinstance(value, bool) or not isinstance(value, int)
                or (self.minimum is not None and value < self.minimum)
                or (self.maximum is not None and value > self.maximum)
                or (self.even and value % 2)):
            raise ValueError(self.describe())
        return int(value)


@dataclass(frozen=True)
class Number:
    """A real number within its bounds (``inf`` allowed where the upper bound is open)."""

    minimum: float | None = None
    maximum: float | None = None
    above: float | None = None  # exclusive lower bound
    below: float | None = None  # exclusive upper bound
    optional: bool = False
    infinite: bool = False

    def describe(self) -> str:
        parts = []
        if self.above is not None:
            parts.append(f"> {self.above:g}")
        if self.minimum is not None:
            parts.append(f">= {self.minimum:g}")
        if self.below is not None:
            parts.append(f"< {self.below:g}")
        if self.maximum is not None:
            parts.append(f"<= {self.maximum:g}")
        text = "a number" + (" " + " and ".join(parts) if parts else "")
        if self.infinite:
            text += ", or inf"
        return text + (", or null" if self.optional else "")

    def check(self, value):
        if value is None and self.optional:
            return None
        if isinstance(value, str) and self.infinite and value.strip().lower() in ("inf", "+inf", ".inf"):
            value = math.inf
        if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value):
            raise ValueError(self.describe())
        value = float(value)
        if math.isinf(value) and not (self.infinite and value > 0):
            raise ValueError(self.describe())
        if ((self.minimum is not None and value < self.minimum) or (self.maximum is not None and value > self.maximum)
                or (self.above is not None and value <= self.above) or (self.below is not None and value >= self.below)):
            raise ValueError(self.describe())
        return value


@dataclass(frozen=True)
class Choice:
    """One of a few values."""

    choices: tuple

    def __init__(self, *choices):
        object.__setattr__(self, "choices", tuple(choices))

    def describe(self) -> str:
        return "one of " + ", ".join(repr(c) for c in self.choices)

    def check(self, value):
        if isinstance(value, bool) or value not in self.choices:
            raise ValueError(self.describe())
        return value


@dataclass(frozen=True)
class Flag:
    """Yes or no: YAML ``true`` or ``false``."""

    def describe(self) -> str:
        return "true or false"

    def check(self, value):
        if not isinstance(value, bool):
            raise ValueError(self.describe())
        return value


@dataclass(frozen=True)
class Numbers:
    """A list of numbers > 0, one per band (``per_band``, checked against the scan set by ``check_bands``);
    a single number for all too when ``scalar``."""

    optional: bool = False
    scalar: bool = False
    infinite: bool = False
    per_band: bool = True

    def describe(self) -> str:
        one = "inf or " if self.infinite else ""
        text = "a list of numbers > 0 (one per band)"
        if self.scalar:
            text = f"a number > 0 ({one}one for every band) or " + text
        return text + (", or null" if self.optional else "")

    def check(self, value):
        if value is None and self.optional:
            return None
        each = Number(above=0, infinite=self.infinite)
        if self.scalar and not isinstance(value, (list, tuple)):
            try:
                return each.check(value)
            except ValueError:
                raise ValueError(self.describe()) from None
        if not isinstance(value, (list, tuple)) or not value:
            raise ValueError(self.describe())
        try:
            return [each.check(v) for v in value]
        except ValueError:
            raise ValueError(self.describe()) from None


def _bounds(minimum, maximum) -> str:
    if minimum is not None and maximum is not None:
        return f" from {minimum} to {maximum}"
    if minimum is not None:
        return f" >= {minimum}"
    if maximum is not None:
        return f" <= {maximum}"
    return ""


def defaults(function) -> dict:
    """The keyword-only parameters of a stage function and their defaults (``progress`` aside)."""
    return {name: p.default for name, p in inspect.signature(function).parameters.items()
            if p.kind is p.KEYWORD_ONLY and name != "progress"}


def check(stage: str, function, specs: dict, params: dict, rules=()) -> dict:
    """Every parameter of ``stage`` (its defaults and ``params``), checked against ``specs``, then against
    ``rules``: ``(holds, text)`` pairs, ``holds(values)`` true when the values agree with each other.

    Raises
    ------
    PaintscanError
        One line naming the stage, the parameter, the value and what is allowed.
    """
    accepted = defaults(function)
    unknown = sorted(set(params) - set(accepted))
    if unknown:
        raise PaintscanError(f"stage {stage} has no parameter(s) {', '.join(unknown)}; "
                             f"it takes: {', '.join(accepted) or 'none'}")
    values = {**accepted, **params}
    out = {}
    for name, value in values.items():
        try:
            out[name] = specs[name].check(value)
        except ValueError as exc:
            raise PaintscanError(f"stage {stage}: parameter {name}={value!r} is not allowed; give {exc}") from None
    for holds, text in rules:
        if not holds(out):
            raise PaintscanError(f"stage {stage}: {text}")
    return out


def check_bands(stage: str, specs: dict, values: dict, bands: int) -> None:
    """Refuse a per-band list of another length than the scan set's ``bands``."""
    for name, spec in specs.items():
        value = values.get(name)
        if getattr(spec, "per_band", False) and isinstance(value, list) and len(value) != bands:
            raise PaintscanError(f"stage {stage}: parameter {name} lists {len(value)} values; the scan set has "
                                 f"{bands} bands (give one value per band, or one for all)")
