"""The one exception type jaxdem raises for bad input."""
from __future__ import annotations


class PerformanceWarning(UserWarning):
    """A scene that will run, but slower than it could (the message says how to mend it)."""


class AccuracyWarning(UserWarning):
    """A scene that will run, but less accurately than the defaults promise (the message
    names what is under-resolved and the setting that mends or accepts it)."""


class SceneError(ValueError):
    """Bad input: the message names the field, the value given and what was expected."""

    def __init__(self, field: str, value, expected: str):
        self.field, self.value, self.expected = field, value, expected
        shown = repr(value)
        if len(shown) > 120:
            shown = shown[:117] + "..."
        super().__init__(f"{field} = {shown}: expected {expected}")
