"""Exceptions raised by lmpbundle."""


class InputError(ValueError):
    """Bad user input: the message names the field, the value and the allowed range."""


def require(condition: object, field: str, value, allowed: str) -> None:
    """Raise :class:`InputError` unless ``condition`` holds (is truthy)."""
    if not condition:
        raise InputError(f"{field} = {value!r} is invalid: allowed {allowed}")
