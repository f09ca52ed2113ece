"""Catalogue of the scene's objects: task objects and unseen distractor shapes.

Each object is a free body built from primitive geoms (fast to render and simulate). Its
`half_extents` give the box SIMPLER's on-target rule uses, `footprint` the radius the layout
sampler keeps clear, and `rest_z` the height of the body origin when it lies on the table.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

_T = mujoco.mjtGeom


@dataclass(frozen=True)
class GeomSpec:
    """One primitive geom of an object, in the object's body frame."""

    type: int  # mujoco.mjtGeom value
    size: tuple[float, ...]  # MuJoCo size parameters of that type
    rgba: tuple[float, float, float, float]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    fromto: tuple[float, ...] | None = None  # capsules given by end points
    collide: bool = True  # False for purely visual details (stems, leaves)
    mass: float | None = None  # kg; None lets MuJoCo use density


@dataclass(frozen=True)
class ObjectSpec:
    """A free-body object: its geoms and the geometric facts the tasks need."""

    name: str
    geoms: tuple[GeomSpec, ...]
    half_extents: tuple[float, float, float]  # box about the body origin, object frame
    footprint: float  # radius (m) kept free of other objects when sampling layouts
    rest_z: float  # body-origin height when resting on the table
    elongated: bool = False  # long axis along body x: grasp across it
    friction: tuple[float, float, float] = (1.0, 0.005, 0.0001)
    tags: tuple[str, ...] = field(default_factory=tuple)


def _capsule_x(half_len: float, radius: float, rgba, mass=None) -> GeomSpec:
    return GeomSpec(_T.mjGEOM_CAPSULE, (radius,), rgba, fromto=(-half_len, 0, 0, half_len, 0, 0),
                    mass=mass)


_ORANGE = (0.95, 0.45, 0.05, 1.0)
TASK_OBJECTS: dict[str, ObjectSpec] = {
    "carrot": ObjectSpec(
        "carrot",
        (_capsule_x(0.04, 0.013, _ORANGE, 0.03),
         GeomSpec(_T.mjGEOM_SPHERE, (0.009,), (0.2, 0.6, 0.15, 1), pos=(-0.055, 0, 0.002),
                  collide=False)),
        (0.053, 0.013, 0.013), 0.058, 0.013, elongated=True, friction=(1.0, 0.01, 0.004)),
    "plate": ObjectSpec(
        "plate",
        (GeomSpec(_T.mjGEOM_CYLINDER, (0.07, 0.005), (0.93, 0.93, 0.9, 1), mass=0.3),
         GeomSpec(_T.mjGEOM_CYLINDER, (0.045, 0.0052), (0.82, 0.82, 0.8, 1), collide=False)),
        (0.07, 0.07, 0.005), 0.075, 0.005),
    "pumpkin": ObjectSpec(
        "pumpkin",
        (GeomSpec(_T.mjGEOM_CYLINDER, (0.03, 0.025), (0.85, 0.35, 0.05, 1), mass=0.2),
         GeomSpec(_T.mjGEOM_CYLINDER, (0.004, 0.008), (0.3, 0.45, 0.1, 1), pos=(0, 0, 0.03),
                  collide=False)),
        (0.03, 0.03, 0.025), 0.035, 0.025, friction=(0.8, 0.005, 0.0001)),
    "spoon": ObjectSpec(
        "spoon",
        (GeomSpec(_T.mjGEOM_BOX, (0.035, 0.0065, 0.005), (0.75, 0.75, 0.78, 1),
                  pos=(-0.015, 0, 0), mass=0.02),
         GeomSpec(_T.mjGEOM_ELLIPSOID, (0.022, 0.014, 0.005), (0.75, 0.75, 0.78, 1),
                  pos=(0.04, 0, 0), mass=0.01)),
        (0.062, 0.014, 0.005), 0.065, 0.005, elongated=True),
    "towel": ObjectSpec(
        "towel",
        (GeomSpec(_T.mjGEOM_BOX, (0.055, 0.055, 0.003), (0.2, 0.35, 0.75, 1), mass=0.05),),
        (0.055, 0.055, 0.003), 0.078, 0.003),
    "green_block": ObjectSpec(
        "green_block",
        (GeomSpec(_T.mjGEOM_BOX, (0.016, 0.016, 0.016), (0.1, 0.7, 0.2, 1), mass=0.03),),
        (0.016, 0.016, 0.016), 0.024, 0.016),
    "yellow_block": ObjectSpec(
        "yellow_block",
        (GeomSpec(_T.mjGEOM_BOX, (0.02, 0.02, 0.02), (0.95, 0.85, 0.1, 1), mass=0.1),),
        (0.02, 0.02, 0.02), 0.03, 0.02),
    "eggplant": ObjectSpec(
        "eggplant",
        (_capsule_x(0.038, 0.018, (0.35, 0.1, 0.45, 1), 0.05),
         GeomSpec(_T.mjGEOM_SPHERE, (0.01,), (0.2, 0.55, 0.15, 1), pos=(-0.055, 0, 0.0),
                  collide=False)),
        (0.056, 0.018, 0.018), 0.06, 0.018, elongated=True, friction=(1.0, 0.01, 0.004)),
    "basket": ObjectSpec(
        "basket",
        (GeomSpec(_T.mjGEOM_BOX, (0.075, 0.06, 0.004), (0.9, 0.75, 0.2, 1), mass=0.4),
         GeomSpec(_T.mjGEOM_BOX, (0.005, 0.065, 0.024), (0.85, 0.7, 0.15, 1),
                  pos=(0.08, 0, 0.02), mass=0.05),
         GeomSpec(_T.mjGEOM_BOX, (0.005, 0.065, 0.024), (0.85, 0.7, 0.15, 1),
                  pos=(-0.08, 0, 0.02), mass=0.05),
         GeomSpec(_T.mjGEOM_BOX, (0.085, 0.005, 0.024), (0.85, 0.7, 0.15, 1),
                  pos=(0, 0.065, 0.02), mass=0.05),
         GeomSpec(_T.mjGEOM_BOX, (0.085, 0.005, 0.024), (0.85, 0.7, 0.15, 1),
                  pos=(0, -0.065, 0.02), mass=0.05)),
        (0.075, 0.06, 0.004), 0.1, 0.004),
}

# Shapes and colours no task uses: the distractor perturbation draws from these.
DISTRACTOR_OBJECTS: dict[str, ObjectSpec] = {
    "red_cube": ObjectSpec(
        "red_cube", (GeomSpec(_T.mjGEOM_BOX, (0.018, 0.018, 0.018), (0.85, 0.1, 0.1, 1),
                              mass=0.05),), (0.018,) * 3, 0.027, 0.018),
    "blue_cylinder": ObjectSpec(
        "blue_cylinder", (GeomSpec(_T.mjGEOM_CYLINDER, (0.02, 0.03), (0.1, 0.2, 0.9, 1),
                                   mass=0.05),), (0.02, 0.02, 0.03), 0.025, 0.03),
    "white_sphere": ObjectSpec(
        "white_sphere", (GeomSpec(_T.mjGEOM_SPHERE, (0.022,), (0.95, 0.95, 0.95, 1),
                                  mass=0.05),), (0.022,) * 3, 0.026, 0.022,
        friction=(1.0, 0.05, 0.05)),
    "teal_capsule": ObjectSpec(
        "teal_capsule", (_capsule_x(0.035, 0.014, (0.0, 0.6, 0.6, 1), 0.04),),
        (0.049, 0.014, 0.014), 0.052, 0.014, elongated=True, friction=(1.0, 0.01, 0.004)),
    "pink_ellipsoid": ObjectSpec(
        "pink_ellipsoid", (GeomSpec(_T.mjGEOM_ELLIPSOID, (0.03, 0.02, 0.015),
                                    (0.95, 0.45, 0.7, 1), mass=0.04),),
        (0.03, 0.02, 0.015), 0.034, 0.015, friction=(1.0, 0.05, 0.05)),
    "black_mug": ObjectSpec(
        "black_mug", (GeomSpec(_T.mjGEOM_CYLINDER, (0.025, 0.035), (0.08, 0.08, 0.08, 1),
                               mass=0.1),
                      GeomSpec(_T.mjGEOM_BOX, (0.006, 0.004, 0.018), (0.08, 0.08, 0.08, 1),
                               pos=(0.03, 0, 0.0), mass=0.01)),
        (0.031, 0.025, 0.035), 0.04, 0.035),
    "cyan_slab": ObjectSpec(
        "cyan_slab", (GeomSpec(_T.mjGEOM_BOX, (0.035, 0.022, 0.008), (0.3, 0.85, 0.95, 1),
                               mass=0.04),), (0.035, 0.022, 0.008), 0.042, 0.008),
}

ALL_OBJECTS: dict[str, ObjectSpec] = {**TASK_OBJECTS, **DISTRACTOR_OBJECTS}


def add_object(spec: mujoco.MjSpec, obj: ObjectSpec) -> None:
    """Add `obj` as a free body named after it (geoms `<name>/<i>`) to the MjSpec."""
    body = spec.worldbody.add_body(name=obj.name, pos=[0.0, 0.0, -1.0 - 0.2 * len(spec.bodies)])
    body.add_freejoint(name=f"{obj.name}/free")
    for i, g in enumerate(obj.geoms):
        kwargs = {"name": f"{obj.name}/{i}", "type": g.type, "rgba": list(g.rgba),
                  "friction": list(obj.friction), "condim": 6 if obj.elongated else 4}
        size = list(g.size) + [0.0] * (3 - len(g.size))
        kwargs["size"] = size
        if g.fromto is not None:
            kwargs["fromto"] = list(g.fromto)
        else:
            kwargs["pos"] = list(g.pos)
        if not g.collide:
            kwargs.update(contype=0, conaffinity=0, density=0.0)
        elif g.mass is not None:
            kwargs["mass"] = g.mass
        body.add_geom(**kwargs)


def yaw_quat(yaw: float) -> np.ndarray:
    """Quaternion (w, x, y, z) of a rotation by `yaw` radians about the world z axis."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
