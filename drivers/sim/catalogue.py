"""The catalogue of simulated spatulas: geometry, material and grasp of each tool.

Ten tools. The first six span the behaviours the paper's appendix describes ("Differences in Physical
Properties of Spatulas"); under the same 6 N press

- ``spatula_1`` (beech wood) barely deforms,
- ``spatula_3`` (thin stainless steel fish slice) bends by centimetres,
- ``spatula_6`` (held out) has the geometry of ``spatula_4`` (within a few per cent) but the stiffness of
  ``spatula_2``: the same outline in a softer material,

and the others lie in between. The last four are the *flexible family*: silicone and polypropylene tools
whose blades (1.6-3.2 mm thick, so a scanner and a signed-distance field resolve them) bend by 8-14 mm at
5 N and 22-25 mm at 10 N, like the visibly bending kitchen spatulas of the paper's dataset: ``spatula_7`` and
``spatula_8`` train, ``spatula_9`` and ``spatula_10`` are held out. Deflection at 10 N (``rig sim inspect``):

========== ===== ======== ================
tool       split material 10 N deflection
========== ===== ======== ================
spatula_1  train wood     0.16 mm
spatula_2  train nylon    3.8 mm
spatula_3  train steel    33.7 mm (0.5 mm blade)
spatula_4  train GF nylon 1.1 mm
spatula_5  test  bamboo   0.75 mm
spatula_6  test  nylon    3.7 mm
spatula_7  train silicone 25.0 mm
spatula_8  train PP       22.0 mm
spatula_9  test  silicone 21.7 mm
spatula_10 test  PP       22.7 mm
========== ===== ======== ================

``rig sim inspect`` (``drivers.sim.inspect``) plots the force-deflection curve of each tool; the numbers are
typical of kitchen utensils of these materials.

**Stiffness is hidden from the learner.** ``youngs_modulus`` and ``poisson_ratio`` are read only by the
simulator's mechanics (``drivers.sim.spatula``). Nothing that is published on the bus or written to a
recording may carry them: use :meth:`SpatulaSpec.public_dict` (geometry, mass and grasp only) wherever a
catalogue entry leaves the simulator.

Tool frame (see ``drivers.sim.spatula``): the handle is a cylinder from the tool-frame origin along +z; the
blade root is at ``z = handle_length``; the blade runs along +z (tilted by ``blade_bend_rad`` about the tool x
axis for an offset turner), its width along tool x and its thickness along tool y.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

from drivers.sim.geometry import make_transform, rpy_to_matrix
from rig.errors import RigError

__all__ = [
    "SPATULAS",
    "BladeOutline",
    "SpatulaSpec",
    "UnknownObjectError",
    "get_object",
    "object_ids",
]

#: Smallest half-width the outline reports (m): a fully rounded tip ends in a 1 mm flat, not a point, so that
#: the blade's cross-sections never degenerate.
MIN_HALF_WIDTH = 0.5e-3


class UnknownObjectError(RigError, KeyError):
    """An object id that is not in the simulator's catalogue."""

    def __init__(self, object_id: object, valid: list[str]) -> None:
        super().__init__(object_id)
        self.object_id = object_id
        self.valid = valid

    def __str__(self) -> str:
        return (
            f"unknown object id {self.object_id!r}: the simulated catalogue has {', '.join(self.valid)} "
            f"(drivers.sim.catalogue.SPATULAS)"
        )


def _positive(name: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")


@dataclass(frozen=True)
class BladeOutline:
    """The blade's outline in its own plane, as the width profile along the blade.

    ``s`` runs from the root (0) to the tip (``length``), ``u`` across the width (along tool x). The edges are
    straight from ``root_width`` to ``tip_width``; the tip is then shaped by either rounded corners of radius
    ``corner_radius`` (``tip_width / 2`` gives a fully round tip) or a bevel: the tip edge cut at
    ``bevel_deg`` so that the ``u < 0`` corner reaches furthest (a turner's slanted edge).
    """

    root_width: float
    tip_width: float
    corner_radius: float = 0.0
    bevel_deg: float = 0.0

    def __post_init__(self) -> None:
        _positive("BladeOutline.root_width", self.root_width)
        _positive("BladeOutline.tip_width", self.tip_width)
        if not (
            math.isfinite(self.corner_radius) and 0.0 <= self.corner_radius <= self.tip_width / 2 + 1e-12
        ):
            raise ValueError(
                f"BladeOutline.corner_radius must lie in [0, tip_width/2 = {self.tip_width / 2:g}] m, "
                f"got {self.corner_radius!r}"
            )
        if not (math.isfinite(self.bevel_deg) and 0.0 <= self.bevel_deg < 60.0):
            raise ValueError(f"BladeOutline.bevel_deg must lie in [0, 60) degrees, got {self.bevel_deg!r}")
        if self.bevel_deg > 0.0 and self.corner_radius > 0.0:
            raise ValueError("BladeOutline: give either corner_radius or bevel_deg, not both")

    @property
    def kind(self) -> str:
        """A one-word description: rectangular, tapered, rounded, round-tip or bevelled."""
        if self.bevel_deg > 0.0:
            return "bevelled"
        if self.corner_radius >= self.tip_width / 2 - 1e-9:
            return "round-tip"
        if self.corner_radius > 0.0:
            return "rounded"
        return "rectangular" if abs(self.tip_width - self.root_width) < 1e-9 else "tapered"

    def bevel_setback(self) -> float:
        """How far (m, along s) the ``u > 0`` tip corner lies behind the ``u < 0`` one."""
        return self.tip_width * math.tan(math.radians(self.bevel_deg))

    def extent(self, s: np.ndarray, length: float) -> tuple[np.ndarray, np.ndarray]:
        """``(u_lo, u_hi)``: the blade's edges (m, along tool x) at distances ``s`` (m) from the root."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, length)
        hw = 0.5 * (self.root_width + (self.tip_width - self.root_width) * s / length)
        lo, hi = -hw.copy(), hw.copy()
        rc = self.corner_radius
        if rc > 0.0:
            d = np.clip(s - (length - rc), 0.0, rc)
            cut = rc - np.sqrt(np.maximum(rc * rc - d * d, 0.0))
            lo += cut
            hi -= cut
        if self.bevel_deg > 0.0:
            hw_tip = 0.5 * self.tip_width
            hi = np.minimum(hi, -hw_tip + (length - s) / math.tan(math.radians(self.bevel_deg)))
        mid = 0.5 * (lo + hi)
        half = np.maximum(0.5 * (hi - lo), MIN_HALF_WIDTH)
        return mid - half, mid + half


@dataclass(frozen=True)
class SpatulaSpec:
    """One simulated spatula. Lengths in metres, angles in radians unless named ``_deg``, SI otherwise.

    Attributes:
        id: catalogue id (``spatula_1`` ...).
        split: ``"train"`` (used for representation learning) or ``"test"`` (held out, zero-shot transfer).
        description: what the tool is meant to resemble.
        material: the blade material (documentation only).
        handle_length, handle_radius: the rigid cylindrical handle, from the tool-frame origin along +z.
        handle_density: effective density of the handle (kg/m^3; a hollow plastic handle is light).
        blade_length: root-to-tip length of the blade along its axis.
        outline: the blade's width profile (:class:`BladeOutline`).
        thickness_root, thickness_tip: blade thickness, varying linearly from root to tip.
        blade_bend_rad: angle between handle axis and blade axis, about the tool x axis (offset turners).
        youngs_modulus: blade material's Young's modulus (Pa). **Sim only**, hidden from the learner.
        poisson_ratio: blade material's Poisson ratio (torsion stiffness). **Sim only**, hidden.
        blade_density: blade material density (kg/m^3).
        friction: Coulomb friction coefficient between the blade and the table (also used on the wok).
        tool_translation, tool_rpy: the grasp, ``T_sensor_tool`` (m, rad; rpy as ``rpy_to_matrix``).
    """

    id: str
    split: Literal["train", "test"]
    description: str
    material: str
    handle_length: float
    handle_radius: float
    handle_density: float
    blade_length: float
    outline: BladeOutline
    thickness_root: float
    thickness_tip: float
    youngs_modulus: float
    poisson_ratio: float
    blade_density: float
    friction: float
    blade_bend_rad: float = 0.0
    tool_translation: tuple[float, float, float] = (0.0, 0.0, 0.015)
    tool_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    _T: np.ndarray = field(default=None, init=False, repr=False, compare=False, hash=False)

    def __post_init__(self) -> None:
        if not isinstance(self.id, str) or not self.id:
            raise ValueError(f"SpatulaSpec.id must be a non-empty string, got {self.id!r}")
        if self.split not in ("train", "test"):
            raise ValueError(f"SpatulaSpec {self.id}: split must be 'train' or 'test', got {self.split!r}")
        for name in (
            "handle_length",
            "handle_radius",
            "handle_density",
            "blade_length",
            "thickness_root",
            "thickness_tip",
            "youngs_modulus",
            "blade_density",
        ):
            _positive(f"SpatulaSpec {self.id}: {name}", getattr(self, name))
        if not isinstance(self.outline, BladeOutline):
            raise ValueError(f"SpatulaSpec {self.id}: outline must be a BladeOutline")
        if not (0.0 <= self.poisson_ratio < 0.5):
            raise ValueError(
                f"SpatulaSpec {self.id}: poisson_ratio must lie in [0, 0.5), got {self.poisson_ratio}"
            )
        if not (math.isfinite(self.friction) and 0.0 <= self.friction <= 2.0):
            raise ValueError(f"SpatulaSpec {self.id}: friction must lie in [0, 2], got {self.friction}")
        if not abs(self.blade_bend_rad) < math.radians(45.0):
            raise ValueError(f"SpatulaSpec {self.id}: |blade_bend_rad| must be below 45 degrees")
        if self.outline.bevel_setback() > 0.5 * self.blade_length:
            raise ValueError(f"SpatulaSpec {self.id}: the bevel cuts away more than half the blade")
        if max(self.thickness_root, self.thickness_tip) > 0.25 * min(
            self.outline.root_width, self.outline.tip_width
        ):
            raise ValueError(f"SpatulaSpec {self.id}: the blade must be thin (thickness <= width / 4)")
        for name in ("tool_translation", "tool_rpy"):
            v = getattr(self, name)
            if len(v) != 3 or not all(math.isfinite(float(x)) for x in v):
                raise ValueError(f"SpatulaSpec {self.id}: {name} must be three finite numbers, got {v!r}")
            object.__setattr__(self, name, tuple(float(x) for x in v))
        T = make_transform(rpy_to_matrix(*self.tool_rpy), self.tool_translation)
        T.setflags(write=False)
        object.__setattr__(self, "_T", T)

    # --- derived geometry -------------------------------------------------------------------------------
    @property
    def T_sensor_tool(self) -> np.ndarray:
        """(4, 4) pose of the tool frame in the F/T sensor frame (read-only array)."""
        return self._T

    @property
    def total_length(self) -> float:
        """Handle plus blade length along the tool axis (m)."""
        return self.handle_length + self.blade_length

    def thickness(self, s: np.ndarray) -> np.ndarray:
        """Blade thickness (m) at distances ``s`` from the root."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.blade_length)
        return self.thickness_root + (self.thickness_tip - self.thickness_root) * s / self.blade_length

    def extent(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Blade edges ``(u_lo, u_hi)`` (m) at distances ``s`` from the root."""
        return self.outline.extent(s, self.blade_length)

    @property
    def handle_mass(self) -> float:
        return float(self.handle_density * math.pi * self.handle_radius**2 * self.handle_length)

    @property
    def blade_mass(self) -> float:
        s = np.linspace(0.0, self.blade_length, 401)
        lo, hi = self.extent(s)
        return float(self.blade_density * np.trapezoid((hi - lo) * self.thickness(s), s))

    @property
    def mass(self) -> float:
        """Total tool mass (kg)."""
        return self.handle_mass + self.blade_mass

    def public_dict(self) -> dict[str, Any]:
        """Everything a learner or a recording may see: geometry, mass, grasp. No stiffness."""
        d = asdict(self)
        for hidden in ("youngs_modulus", "poisson_ratio", "_T"):
            d.pop(hidden, None)
        d["outline"]["kind"] = self.outline.kind
        d["mass"] = self.mass
        d["total_length"] = self.total_length
        return d


def _catalogue() -> dict[str, SpatulaSpec]:
    specs = [
        SpatulaSpec(
            id="spatula_1",
            split="train",
            description="beech wood spatula with a thick, rounded blade: nearly rigid",
            material="beech wood (along the grain)",
            handle_length=0.120,
            handle_radius=0.0110,
            handle_density=700.0,
            blade_length=0.085,
            outline=BladeOutline(root_width=0.050, tip_width=0.056, corner_radius=0.012),
            thickness_root=0.0060,
            thickness_tip=0.0035,
            youngs_modulus=12.0e9,
            poisson_ratio=0.35,
            blade_density=720.0,
            friction=0.45,
        ),
        SpatulaSpec(
            id="spatula_2",
            split="train",
            description="nylon turner, wide tapered blade",
            material="polyamide 66",
            handle_length=0.115,
            handle_radius=0.0120,
            handle_density=600.0,
            blade_length=0.090,
            outline=BladeOutline(root_width=0.055, tip_width=0.072, corner_radius=0.006),
            thickness_root=0.0034,
            thickness_tip=0.0021,
            youngs_modulus=2.8e9,
            poisson_ratio=0.39,
            blade_density=1140.0,
            friction=0.30,
        ),
        SpatulaSpec(
            id="spatula_3",
            split="train",
            description="flexible stainless steel fish slice with a bevelled edge: very compliant",
            material="stainless steel (AISI 420, hardened)",
            handle_length=0.110,
            handle_radius=0.0110,
            handle_density=900.0,
            blade_length=0.100,
            outline=BladeOutline(root_width=0.040, tip_width=0.062, bevel_deg=12.0),
            thickness_root=0.00050,
            thickness_tip=0.00042,
            youngs_modulus=200.0e9,
            poisson_ratio=0.29,
            blade_density=7800.0,
            friction=0.20,
        ),
        SpatulaSpec(
            id="spatula_4",
            split="train",
            description="glass-fibre reinforced nylon turner, straight tip",
            material="polyamide 66, 30 % glass fibre",
            handle_length=0.112,
            handle_radius=0.0115,
            handle_density=650.0,
            blade_length=0.088,
            outline=BladeOutline(root_width=0.060, tip_width=0.074, corner_radius=0.004),
            thickness_root=0.0032,
            thickness_tip=0.0022,
            youngs_modulus=9.0e9,
            poisson_ratio=0.35,
            blade_density=1370.0,
            friction=0.30,
        ),
        SpatulaSpec(
            id="spatula_5",
            split="test",
            description="bamboo turner with a slanted edge and a slight offset",
            material="bamboo (along the fibres)",
            handle_length=0.118,
            handle_radius=0.0105,
            handle_density=650.0,
            blade_length=0.082,
            outline=BladeOutline(root_width=0.052, tip_width=0.060, bevel_deg=18.0),
            thickness_root=0.0042,
            thickness_tip=0.0024,
            youngs_modulus=15.0e9,
            poisson_ratio=0.30,
            blade_density=800.0,
            friction=0.40,
            blade_bend_rad=math.radians(6.0),
        ),
        SpatulaSpec(
            id="spatula_6",
            split="test",
            description=(
                "looks like spatula_4 (same outline within 2 %) but unfilled nylon: as soft as spatula_2"
            ),
            material="polyamide 66 (unfilled)",
            handle_length=0.112,
            handle_radius=0.0115,
            handle_density=620.0,
            blade_length=0.089,
            outline=BladeOutline(root_width=0.061, tip_width=0.075, corner_radius=0.004),
            thickness_root=0.0032,
            thickness_tip=0.0022,
            youngs_modulus=2.8e9,
            poisson_ratio=0.39,
            blade_density=1140.0,
            friction=0.30,
        ),
        SpatulaSpec(
            id="spatula_7",
            split="train",
            description="silicone spatula, soft rounded blade over a thin nylon core: bends by centimetres",
            material="silicone over a polyamide core (effective modulus of the laminate)",
            handle_length=0.118,
            handle_radius=0.0110,
            handle_density=650.0,
            blade_length=0.095,
            outline=BladeOutline(root_width=0.048, tip_width=0.056, corner_radius=0.016),
            thickness_root=0.0030,
            thickness_tip=0.0020,
            youngs_modulus=1.0e9,
            poisson_ratio=0.45,
            blade_density=1200.0,
            friction=0.50,
        ),
        SpatulaSpec(
            id="spatula_8",
            split="train",
            description="polypropylene turner with a wide, thin blade: bends by centimetres",
            material="polypropylene",
            handle_length=0.114,
            handle_radius=0.0120,
            handle_density=600.0,
            blade_length=0.092,
            outline=BladeOutline(root_width=0.058, tip_width=0.076, corner_radius=0.006),
            thickness_root=0.0026,
            thickness_tip=0.0016,
            youngs_modulus=1.4e9,
            poisson_ratio=0.42,
            blade_density=905.0,
            friction=0.35,
        ),
        SpatulaSpec(
            id="spatula_9",
            split="test",
            description="narrow silicone spatula over a nylon core (held out): like spatula_7, narrower",
            material="silicone over a polyamide core (effective modulus of the laminate)",
            handle_length=0.120,
            handle_radius=0.0105,
            handle_density=650.0,
            blade_length=0.090,
            outline=BladeOutline(root_width=0.044, tip_width=0.050, corner_radius=0.012),
            thickness_root=0.0032,
            thickness_tip=0.0020,
            youngs_modulus=0.9e9,
            poisson_ratio=0.45,
            blade_density=1200.0,
            friction=0.50,
        ),
        SpatulaSpec(
            id="spatula_10",
            split="test",
            description="polypropylene turner with a slanted edge (held out): like spatula_8, bevelled",
            material="polypropylene",
            handle_length=0.116,
            handle_radius=0.0115,
            handle_density=600.0,
            blade_length=0.094,
            outline=BladeOutline(root_width=0.054, tip_width=0.068, bevel_deg=15.0),
            thickness_root=0.0028,
            thickness_tip=0.0017,
            youngs_modulus=1.3e9,
            poisson_ratio=0.42,
            blade_density=905.0,
            friction=0.35,
        ),
    ]
    return {s.id: s for s in specs}


#: The simulated catalogue, by id. Train tools: spatula_1..4, 7, 8; held out: spatula_5, 6, 9, 10.
SPATULAS: dict[str, SpatulaSpec] = _catalogue()


def object_ids(split: str | None = None) -> list[str]:
    """Catalogue ids, optionally only those of one split (``"train"`` or ``"test"``)."""
    if split not in (None, "train", "test"):
        raise ValueError(f"split must be 'train', 'test' or None, got {split!r}")
    return [k for k, s in SPATULAS.items() if split is None or s.split == split]


def get_object(object_id: str) -> SpatulaSpec:
    """The catalogue entry ``object_id``; raises :class:`UnknownObjectError` listing the valid ids."""
    try:
        return SPATULAS[object_id]
    except (KeyError, TypeError) as err:
        raise UnknownObjectError(object_id, list(SPATULAS)) from err
