"""material.py
---------------
Ribbon material and weave geometry of a bar & hinge model (paper, section 3).

Units: lengths in mm, forces in N, stresses in MPa (N/mm^2).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace


@dataclass(frozen=True)
class Material:
    """Ribbon material, ribbon geometry and the paper's calibration constants.

    Defaults are the paper's Mylar sheets (7.5 mil polyester, 10 mm ribbons, 0.5 mm gap).

    Parameters
    ----------
    E : float
        Young's modulus, MPa.
    nu : float
        Poisson's ratio, in (-1, 0.5).
    t : float
        Ribbon thickness, mm.
    w : float
        Ribbon width, mm.
    d : float
        Gap between crossing ribbons, mm; the cell pitch is ``a = w + d``.
    C_B : float
        Bending stiffness calibration constant, eq. (1).
    C_A : float
        Stretching stiffness calibration constant, eq. (2).
    """

    E: float = 3100.0
    nu: float = 0.38
    t: float = 0.1905
    w: float = 10.0
    d: float = 0.5
    C_B: float = 10.0
    C_A: float = 0.36

    def __post_init__(self) -> None:
        for name in ("E", "nu", "t", "w", "d", "C_B", "C_A"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"Material.{name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"Material.{name} must be finite, got {value!r}")
        for name in ("E", "t", "w", "C_B", "C_A"):
            if getattr(self, name) <= 0:
                raise ValueError(f"Material.{name} must be > 0, got {getattr(self, name)!r}")
        if self.d < 0:
            raise ValueError(f"Material.d (gap) must be >= 0, got {self.d!r}")
        if not -1.0 < self.nu < 0.5:
            raise ValueError(f"Material.nu must lie in (-1, 0.5), got {self.nu!r}")

    @property
    def a(self) -> float:
        """Cell pitch ``w + d``, mm."""
        return self.w + self.d

    def replace(self, **changes: float) -> "Material":
        """A copy with some fields changed (validated)."""
        return replace(self, **changes)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "Material":
        unknown = set(data) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown Material field(s): {sorted(unknown)}")
        return cls(**data)


MYLAR = Material()
