"""Q formats of the fixed-point signals: an ``int32_t`` raw with ``frac`` fractional bits stands
for raw / 2^frac. The format that holds a magnitude, quantisation to a format, the format's
name, and the raw shift between two formats.
"""
from __future__ import annotations

import math

INT32_MAX = 2**31 - 1
INT32_MIN = -(2**31)
MAX_FRAC = 62  # fractional bits of a constant at most (small coefficients)


def frac_for(mag: float, margin: float) -> int:
    """Most fractional bits that hold |value| <= mag * (1 + margin) in an int32."""
    m = mag * (1.0 + margin)
    if m <= 0.0:
        return 30
    return int(min(MAX_FRAC, math.floor(math.log2(INT32_MAX / m))))


INT16_MAX = 2**15 - 1


def frac_for16(mag: float) -> int:
    """Most fractional bits that hold |value| <= mag in an int16 (a 16-bit coefficient)."""
    if mag <= 0.0:
        return 14
    return int(min(MAX_FRAC, math.floor(math.log2(INT16_MAX / mag))))


def quantise(value: float, frac: int) -> int:
    raw = round(value * 2.0**frac)
    if not INT32_MIN <= raw <= INT32_MAX:
        raise ValueError(f"value {value!r} does not fit an int32 with {frac} fractional bits")
    return int(raw)


def format_name(frac: int) -> str:
    return f"Q{31 - frac}.{frac}"


def raw_shift(x: int, s: int) -> int:
    """Raw x moved s bits to the right (rounding) or -s bits to the left (exact)."""
    return (x + (1 << (s - 1))) >> s if s > 0 else x << -s

