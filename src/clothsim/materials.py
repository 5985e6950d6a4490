"""Fabric materials in SI units, and the named presets.

A material describes the fabric, not the mesh: the solvers turn these continuum quantities into
per-spring and per-constraint values (see `clothsim.model`), so the same material drapes the same
way at any resolution, up to discretisation error. The one exception is `DISCRETE_FIELDS`: a
problem stated per spring and per particle (the classic mass-spring benchmark) gives those values
directly, and then the drape does depend on the resolution, as that problem intends.

Where the preset values come from
---------------------------------
- Areal density: typical fabric weights. Plain-weave cotton shirting is 100-200 g/m^2, silk
  habotai/charmeuse 40-80 g/m^2, 12 oz denim about 400 g/m^2 and 1.2 mm garment leather
  1.0-1.5 kg/m^2 (textile weight tables; 1 oz/yd^2 = 33.9 g/m^2).
- Bending stiffness: Kawabata (KES-FB2) bending rigidity B of apparel fabrics, 0.01-0.2
  gf cm^2/cm for shirtings and silks, about 0.5-1 for denim, several units for leather
  (Kawabata & Niwa 1989, "Fabric performance in clothing and clothing manufacture",
  J. Text. Inst. 80; 1 gf cm^2/cm = 9.81e-5 N m).
- Stretch and shear stiffness: KES-FB1 tensile and shear tests report initial membrane moduli of
  order 10^3-10^4 N/m for woven apparel fabrics and shear moduli an order of magnitude lower;
  leather is stiffer in tension (E ~ 10-50 MPa at 1.2 mm). The values below sit in those ranges;
  like every cloth simulator we use the initial (small-strain) modulus and no nonlinear
  strain-stiffening.
- Air damping: linearised air drag on motion normal to the cloth, c / density, with c of order
  0.3 kg/(m^2 s) for slow motion; lighter fabrics are damped faster.
- Thickness is the collision thickness (a few fabric thicknesses, so layers and colliders keep a
  visible gap), and friction the cloth-on-cloth Coulomb coefficient (0.3-0.6 measured for woven
  fabrics).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

__all__ = ["Material", "MATERIAL_PRESETS", "material_preset", "DISCRETE_FIELDS"]

DISCRETE_FIELDS = ("spring_stiffness", "spring_damping", "particle_mass")
"""Material fields that give the discrete mass-spring model directly (per spring, per particle)
instead of the fabric's continuum moduli; None (the default) when not used."""


@dataclass(frozen=True)
class Material:
    """A cloth material, SI units throughout.

    Attributes:
        density: areal density [kg/m^2].
        stretch_stiffness: membrane (2-D Young's) modulus [N/m]: the force per unit width
            that stretches a strip by 100 per cent at small strain.
        shear_stiffness: in-plane shear modulus [N/m].
        bend_stiffness: bending rigidity [N m]: bending moment per unit width per unit curvature.
        damping: air drag on motion normal to the cloth [1/s] (0 = none).
        internal_damping: stiffness-proportional (Rayleigh) damping time [s]: a spring of
            stiffness k gets the damping coefficient internal_damping * k [N s/m].
        thickness: collision thickness [m]: cloth keeps this distance from colliders.
        friction: cloth-on-cloth Coulomb friction coefficient (self-contact).
        spring_stiffness: discrete spring model (mass-spring solver only): when set, every
            stretch, shear and bending spring gets this stiffness [N/m] instead of one derived
            from the moduli above (which are then unused), as in the classic reference problem
            that other frameworks run; None (default) derives the springs from the fabric.
        spring_damping: damping coefficient [N s/m] of every spring along its axis, with
            spring_stiffness (default 0 then); None uses internal_damping * k.
        particle_mass: mass of every particle [kg] instead of density times the lumped
            vertex area; None (default) uses density.
    """

    density: float = 0.15
    stretch_stiffness: float = 5000.0
    shear_stiffness: float = 500.0
    bend_stiffness: float = 1e-5
    damping: float = 2.0
    internal_damping: float = 2e-5
    thickness: float = 0.004
    friction: float = 0.4
    spring_stiffness: float | None = None
    spring_damping: float | None = None
    particle_mass: float | None = None

    def with_overrides(self, **overrides: float) -> Material:
        """Return a copy with the given fields replaced."""
        return replace(self, **overrides)

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    def validate(self) -> list[tuple[str, float, str]]:
        """Return (field, value, what is allowed) for every invalid field; empty when valid."""
        problems = []
        positive = ("density", "stretch_stiffness", "thickness", "spring_stiffness", "particle_mass")
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None and f.name in DISCRETE_FIELDS:
                continue
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                problems.append((f.name, value, "a number"))
            elif not math.isfinite(value):
                problems.append((f.name, value, "a finite number"))
            elif f.name in positive and value <= 0:
                problems.append((f.name, value, "a number > 0"))
            elif value < 0:
                problems.append((f.name, value, "a number >= 0"))
        if not problems and self.shear_stiffness > self.stretch_stiffness:
            problems.append(
                (
                    "shear_stiffness",
                    self.shear_stiffness,
                    f"at most stretch_stiffness ({self.stretch_stiffness})",
                )
            )
        if not problems and self.spring_damping is not None and self.spring_stiffness is None:
            problems.append(("spring_damping", self.spring_damping, "given together with spring_stiffness"))
        return problems


MATERIAL_PRESETS: dict[str, Material] = {
    "cotton": Material(
        density=0.15,
        stretch_stiffness=5000.0,
        shear_stiffness=500.0,
        bend_stiffness=1e-5,
        damping=2.0,
        thickness=0.004,
        friction=0.45,
    ),
    "silk": Material(
        density=0.06,
        stretch_stiffness=2000.0,
        shear_stiffness=100.0,
        bend_stiffness=1e-6,
        damping=5.0,
        thickness=0.003,
        friction=0.3,
    ),
    "denim": Material(
        density=0.40,
        stretch_stiffness=20000.0,
        shear_stiffness=2000.0,
        bend_stiffness=6e-5,
        damping=0.8,
        thickness=0.005,
        friction=0.5,
    ),
    "leather": Material(
        density=1.2,
        stretch_stiffness=40000.0,
        shear_stiffness=8000.0,
        bend_stiffness=4e-4,
        damping=0.3,
        thickness=0.006,
        friction=0.6,
    ),
}
"""Named presets; see the module docstring for where the values come from."""


def material_preset(name: str) -> Material:
    """Return the preset called `name`; KeyError lists the known names."""
    try:
        return MATERIAL_PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown material {name!r}; known: {', '.join(MATERIAL_PRESETS)}") from None
