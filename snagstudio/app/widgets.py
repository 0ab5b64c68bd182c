"""widgets.py
-----------
Small helpers for writing to viser GUI and scene handles.
"""

from __future__ import annotations

import numpy as np


def _assign(handle, attr: str, value) -> None:
    """``setattr`` on a viser handle (viser drops unchanged values, after casting them by type hint)."""
    setattr(handle, attr, value)


def _assign_changed(handle, attr: str, value) -> bool:
    """Assign only when the handle holds something else; returns True if it did.

    viser itself sends nothing for an unchanged value, but only after casting it through the prop's
    type hints (~0.1 ms each); comparing first keeps a click's GUI sync to a few microseconds.
    """
    old = getattr(handle, attr)
    if isinstance(old, np.ndarray) or isinstance(value, np.ndarray):
        same = np.array_equal(np.asarray(old), np.asarray(value))
    else:
        same = type(old) is type(value) and old == value
    if not same:
        setattr(handle, attr, value)
    return not same


def duration_text(seconds: float) -> str:
    """'40 s', '12 min', '3 h 10 min'."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    h, m = divmod(int(round(seconds / 60)), 60)
    return f"{h} h {m} min"
