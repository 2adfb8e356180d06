"""The built-in simulated scenes: which pybullet_data assets go where, the room, the camera path, the queries.

Everything here is plain data; :mod:`o2vmap.datasets.sim` turns a :class:`SceneSpec` and a seed into bodies
and frames. Scales (``globalScaling``) bring each asset to a real-world size; each asset's comment says which.
"""

from __future__ import annotations

from dataclasses import dataclass, field

RGBA = tuple[float, float, float, float]

# table/table.urdf gives its legs no collision shapes, so its pybullet AABB would miss them; this copy adds
# them (same meshes, same texture) so that every visible part of the table lies inside the AABB.
TABLE_URDF = """<?xml version="1.0" ?>
<robot name="table">
  <link name="baseLink">
    <inertial><mass value="0"/><inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial>
    <visual><origin xyz="0 0 0.6"/>
      <geometry><mesh filename="{data}/table/table.obj" scale="1.5 1 0.05"/></geometry>
      <material name="white"><color rgba="1 1 1 1"/></material></visual>
    <collision><origin xyz="0 0 0.6"/><geometry><box size="1.5 1 0.05"/></geometry></collision>
{legs}  </link>
</robot>
"""
TABLE_LEG = """    <visual><origin xyz="{x} {y} 0.29"/>
      <geometry><mesh filename="{data}/table/table.obj" scale="0.1 0.1 0.58"/></geometry>
      <material name="white"><color rgba="1 1 1 1"/></material></visual>
    <collision><origin xyz="{x} {y} 0.29"/><geometry><box size="0.1 0.1 0.58"/></geometry></collision>
"""


@dataclass(frozen=True)
class ObjectSpec:
    """One object to place: an asset, its class name and where it may go."""

    cls: str
    """Class name written to gt/objects.json (what a text query should find)."""
    asset: str
    """URDF (or ``.sdf``) path inside pybullet_data, or ``"@table"`` for the table with full collision."""
    scale: float = 1.0
    """``globalScaling`` giving a real-world size."""
    region: tuple[float, float, float, float] = (-1.0, -1.0, 1.0, 1.0)
    """``(x0, y0, x1, y1)``: where the object's centre may go, in meters on the floor, or in fractions
    (``0..1``) of the support's top when ``on`` is set."""
    on: str | None = None
    """Class name of the support to stand on (its top face), or None for the floor."""
    yaw: tuple[float, float] = (-3.14159, 3.14159)
    """Range of the random rotation about the vertical axis, radians."""
    roll: float = 0.0
    """Fixed rotation about x before the yaw (for assets modelled lying down), radians."""
    color: RGBA | None = None
    """Override the color of every visual shape of the body."""
    visual_margin: float = 0.0
    """How far (meters, at this scale) the visual mesh is known to reach beyond the collision shapes, i.e.
    beyond pybullet's AABB; the geometry test allows it on top of its tolerance."""


@dataclass(frozen=True)
class TrajectorySpec:
    """A smooth closed camera path around ``center`` looking at ``target`` (both wander sinusoidally)."""

    center: tuple[float, float]
    """Centre of the path in the floor plane, meters."""
    radius: tuple[float, float]
    """Semi-axes of the elliptic path, meters."""
    height: float
    """Mean camera height, meters."""
    target: tuple[float, float, float]
    """Mean look-at point, meters."""
    arc: float = 360.0
    """Degrees of the path covered by the whole sequence (360 = all around)."""
    radius_wobble: float = 0.15
    """Relative radius change along the path (brings the camera closer: partial views)."""
    height_wobble: float = 0.15
    """Height change along the path, meters."""
    target_wobble: tuple[float, float, float] = (0.3, 0.3, 0.1)
    """Amplitude of the look-at point's motion, meters."""


@dataclass(frozen=True)
class SceneSpec:
    """A named scene: room, objects, camera path and the text queries with their ground-truth classes."""

    name: str
    """Scene name (``--scene``)."""
    description: str
    """One line for ``--help``."""
    room: tuple[float, float, float]
    """Room size ``(x, y, height)`` in meters, centred on the origin."""
    objects: tuple[ObjectSpec, ...]
    """The objects, placed in this order (supports before what stands on them)."""
    trajectory: TrajectorySpec
    """The camera path."""
    queries: tuple[tuple[str, tuple[str, ...]], ...]
    """``(text, classes that answer it)``."""
    floor_texture: str = "checker_grid.jpg"
    """pybullet_data image for the floor."""
    wall_texture: str = "tex256.png"
    """pybullet_data image for the walls and ceiling."""
    wall_color: RGBA = (0.85, 0.82, 0.75, 1.0)
    """Tint of the wall texture."""
    room_classes: tuple[str, str, str] | None = ("floor", "wall", "ceiling")
    """Classes of the room's ``(floor, walls, ceiling)`` in the ground truth: each surface (the floor, each of the
    four walls, the ceiling) is an instance of its class, numbered after the objects, as every real room's ground
    truth labels them; the queries need not name them. None: the room is unlabelled (instance 0)."""
    extra: dict[str, str] = field(default_factory=dict)
    """Free-form notes."""


MUG = ObjectSpec("mug", "objects/mug.urdf", 1.0)  # 13 cm
SOCCER = ObjectSpec("soccer ball", "soccerball.urdf", 0.22)  # 22 cm
TEDDY = ObjectSpec("teddy bear", "teddy_vhacd.urdf", 3.0, roll=1.5708)  # 30 cm
DUCK = ObjectSpec("rubber duck", "duck_vhacd.urdf", 2.0, roll=1.5708)  # 18 cm (a large bath duck)
TRAY = ObjectSpec("tray", "tray/traybox.urdf", 0.7)  # 42 cm
R2D2 = ObjectSpec("robot", "r2d2.urdf", 1.0)  # 93 cm toy robot
BIKE = ObjectSpec("bicycle", "bicycle/bike.urdf", 0.6)  # 1.74 m long, 1.07 m high
# the kiva pod's visual mesh reaches up to 3.5 cm (measured, at 0.8 scale) beyond its collision boxes
SHELF = ObjectSpec("shelf", "kiva_shelf/model.sdf", 0.8, visual_margin=0.04)  # 0.73 x 0.70 x 1.84 m
TABLE = ObjectSpec("table", "@table", 1.15)  # 1.73 x 1.15 m, 0.72 m high
SIDE_TABLE = ObjectSpec("side table", "table_square/table_square.urdf", 1.1)  # 0.66 m square, 0.7 m high
CUBE = ObjectSpec("box", "cube.urdf", 0.3, color=(0.72, 0.52, 0.3, 1.0))  # 30 cm cardboard box


def _at(spec: ObjectSpec, **changes: object) -> ObjectSpec:
    values = {**spec.__dict__, **changes}
    return ObjectSpec(**values)  # type: ignore[arg-type]


SCENES: dict[str, SceneSpec] = {
    s.name: s
    for s in (
        SceneSpec(
            name="tabletop",
            description="A table with a mug, a teddy bear, a rubber duck, a soccer ball and a tray.",
            room=(5.0, 5.0, 2.8),
            objects=(
                _at(TABLE, region=(-0.1, -0.1, 0.1, 0.1), yaw=(-0.3, 0.3)),
                _at(TRAY, on="table", region=(0.6, 0.55, 0.85, 0.8)),
                _at(MUG, on="table", region=(0.1, 0.1, 0.45, 0.4)),
                _at(TEDDY, on="table", region=(0.1, 0.6, 0.45, 0.9)),
                _at(DUCK, on="table", region=(0.55, 0.1, 0.9, 0.4)),
                _at(SOCCER, region=(0.9, -0.9, 1.3, -0.6)),
            ),
            trajectory=TrajectorySpec(center=(0.0, 0.0), radius=(1.6, 1.4), height=1.45, target=(0.0, 0.0, 0.65)),
            queries=(
                ("mug", ("mug",)),
                ("teddy bear", ("teddy bear",)),
                ("rubber duck", ("rubber duck",)),
                ("soccer ball", ("soccer ball",)),
                ("tray", ("tray",)),
                ("table", ("table",)),
            ),
        ),
        SceneSpec(
            name="living",
            description="A living room: a table with toys, a robot, a side table with a mug, a ball.",
            room=(6.0, 5.0, 2.8),
            objects=(
                _at(TABLE, region=(-0.6, -0.2, -0.4, 0.2), yaw=(1.37, 1.77)),
                _at(SIDE_TABLE, region=(1.2, 0.9, 1.5, 1.3)),
                _at(R2D2, region=(1.2, -1.4, 1.6, -0.9)),
                _at(TEDDY, on="table", region=(0.2, 0.2, 0.8, 0.45)),
                _at(DUCK, on="table", region=(0.2, 0.6, 0.8, 0.85)),
                _at(MUG, on="side table", region=(0.3, 0.3, 0.7, 0.7)),
                _at(SOCCER, region=(0.2, -1.6, 0.6, -1.2)),
            ),
            trajectory=TrajectorySpec(
                center=(0.2, 0.0), radius=(2.0, 1.6), height=1.5, target=(0.2, 0.0, 0.5), arc=300.0
            ),
            queries=(
                ("teddy bear", ("teddy bear",)),
                ("robot", ("robot",)),
                ("soccer ball", ("soccer ball",)),
                ("coffee mug", ("mug",)),
                ("rubber duck", ("rubber duck",)),
                ("table", ("table", "side table")),
            ),
            floor_texture="checker_blue.png",
        ),
        SceneSpec(
            name="workshop",
            description="A workshop: a bicycle, a storage shelf, a robot, a table with a tray and boxes.",
            room=(7.0, 6.0, 3.0),
            objects=(
                _at(SHELF, region=(-2.95, 2.4, -2.75, 2.5), yaw=(-0.1, 0.1)),
                _at(BIKE, region=(0.6, 1.2, 1.2, 1.6), yaw=(-0.2, 0.2)),
                _at(TABLE, region=(-0.3, -0.9, 0.1, -0.6), yaw=(-0.2, 0.2)),
                _at(TRAY, on="table", region=(0.2, 0.3, 0.45, 0.7)),
                _at(CUBE, on="table", region=(0.65, 0.3, 0.85, 0.7)),
                _at(R2D2, region=(1.8, -1.2, 2.2, -0.8)),
            ),
            trajectory=TrajectorySpec(
                center=(0.0, 0.2), radius=(2.4, 1.8), height=1.6, target=(0.0, 0.2, 0.7), arc=360.0
            ),
            queries=(
                ("bicycle", ("bicycle",)),
                ("shelf", ("shelf",)),
                ("robot", ("robot",)),
                ("tray", ("tray",)),
                ("cardboard box", ("box",)),
            ),
            floor_texture="checker_blue.png",
            wall_texture="checker_grid.jpg",
            wall_color=(0.75, 0.78, 0.82, 1.0),
        ),
        SceneSpec(
            name="cluttered",
            description="A cluttered floor: small objects close together around a tray (partial views).",
            room=(5.0, 5.0, 2.8),
            objects=(
                _at(TRAY, region=(-0.1, -0.1, 0.1, 0.1)),
                _at(MUG, region=(0.35, -0.2, 0.6, 0.2)),
                _at(TEDDY, region=(-0.6, -0.3, -0.35, 0.3)),
                _at(DUCK, region=(-0.2, 0.35, 0.2, 0.6)),
                _at(SOCCER, region=(-0.2, -0.65, 0.2, -0.4)),
                _at(CUBE, region=(0.5, 0.45, 0.8, 0.75)),
                _at(_at(MUG, color=(0.2, 0.4, 0.9, 1.0)), region=(-0.75, 0.45, -0.5, 0.75)),
            ),
            trajectory=TrajectorySpec(
                center=(0.0, 0.0),
                radius=(1.3, 1.2),
                height=1.1,
                target=(0.0, 0.0, 0.1),
                radius_wobble=0.25,
                target_wobble=(0.35, 0.35, 0.05),
            ),
            queries=(
                ("mug", ("mug",)),
                ("teddy bear", ("teddy bear",)),
                ("rubber duck", ("rubber duck",)),
                ("soccer ball", ("soccer ball",)),
                ("box", ("box",)),
            ),
        ),
    )
}
"""The named scenes."""
