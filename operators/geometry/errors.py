"""Errors raised by geometry functions on inputs they cannot handle."""


class GeometryError(ValueError):
    """An input that makes a geometric result meaningless (no valid pixels, degenerate fit, ...).

    The message says what was wrong; stages turn it into the row's `error` reason.
    """
