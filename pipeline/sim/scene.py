"""Asset-free SetTable-like kitchen, built from primitive boxes, spheres and cylinders (no downloads).

World frame: z up, metres. The free floor around the origin is where the Fetch spawns; the fixtures stand
around it:

* **kitchen counter** (articulation ``counter``): front face at ``x = counter_front_x`` facing -x, with one
  **drawer** on a prismatic joint (``drawer_joint``, 0 = closed, ``drawer_range`` = fully out, sliding
  towards -x) and a horizontal bar handle on the drawer front. The **bowl** starts on the counter top.
* **fridge** (articulation ``fridge``): front face at ``x = fridge_front_x`` facing -x, an open-front
  compartment above a shelf, and a **door** on a revolute joint about z (``door_joint``, hinge on the +y
  edge, 0 = closed, ``door_range`` = swung open towards -x/+y) with a horizontal bar handle near its free
  edge. The **apple** starts on the shelf of the tall fresh-food compartment.
* **dining table** (static actor ``table``): front edge at ``x = table_front_x`` facing +x; place goals lie
  on its top.

``SceneLayout`` holds every dimension; the builders below only read it, and the experts read the same
numbers (privileged state), so geometry and experts cannot drift apart.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import sapien

from mani_skill.agents.robots.fetch import FETCH_BASE_COLLISION_BIT, FETCH_WHEELS_COLLISION_BIT
from mani_skill.utils.building.ground import build_ground

WOOD = (0.55, 0.38, 0.22)
WHITE = (0.88, 0.88, 0.86)
STEEL = (0.55, 0.57, 0.6)
DARK = (0.15, 0.15, 0.17)
WALL = (0.78, 0.74, 0.66)
APPLE_RED = (0.75, 0.08, 0.06)
STEM_GREEN = (0.2, 0.45, 0.1)
BOWL_BLUE = (0.2, 0.35, 0.75)


@dataclass
class SceneLayout:
    # kitchen counter + drawer
    counter_front_x: float = 1.9
    counter_center_y: float = -1.1
    counter_width: float = 1.2
    counter_depth: float = 0.6
    counter_height: float = 0.9
    drawer_width: float = 0.5
    drawer_z: tuple[float, float] = (0.60, 0.84)  # bottom, top of the drawer opening
    drawer_depth: float = 0.5
    drawer_range: float = 0.35  # metres of travel
    drawer_handle_z: float = 0.75
    # fridge + door
    fridge_front_x: float = 1.9
    fridge_center_y: float = 0.95
    fridge_width: float = 0.7
    fridge_depth: float = 0.65
    fridge_height: float = 1.8
    shelf_z: float = 0.8  # top of the shelf the apple stands on
    compartment_top_z: float = 1.62
    door_thickness: float = 0.04
    door_range: float = float(np.pi / 2)
    fridge_handle_z: float = 1.0
    fridge_handle_inset: float = 0.12  # handle centre distance from the door's free edge
    # dining table
    table_front_x: float = -1.1
    table_center_y: float = 0.0
    table_depth: float = 0.8
    table_width: float = 1.4
    table_height: float = 0.76
    # handles (both fixtures): horizontal bars (along y) standing off the front face, wide enough apart for
    # a top-down pinch whose fingers close along the pulling direction
    handle_standoff: float = 0.075  # face to bar centre
    handle_half_thickness: float = 0.008
    handle_half_length: float = 0.07
    # objects
    apple_radius: float = 0.033
    bowl_radius: float = 0.042
    bowl_height: float = 0.05

    @property
    def fridge_hinge_xy(self) -> np.ndarray:
        return np.array([self.fridge_front_x - self.door_thickness, self.fridge_center_y + self.fridge_width / 2])

    @property
    def drawer_handle_closed(self) -> np.ndarray:
        """Handle bar centre (world) with the drawer closed."""
        return np.array([self.counter_front_x - 0.02 - self.handle_standoff, self.counter_center_y,
                         self.drawer_handle_z])

    def fridge_handle_at(self, angle: float) -> np.ndarray:
        """Handle bar centre (world) with the door open by ``angle`` rad."""
        hx, hy = self.fridge_hinge_xy
        # handle relative to the hinge when closed: in front of the door, near the free (-y) edge
        rel = np.array([-self.handle_standoff, -(self.fridge_width - self.fridge_handle_inset)])
        c, s = np.cos(-angle), np.sin(-angle)
        rot = np.array([[c, -s], [s, c]]) @ rel
        return np.array([hx + rot[0], hy + rot[1], self.fridge_handle_z])


def _box(builder, center, half, color, collision: bool = True, density: float = 1000.0) -> None:
    pose = sapien.Pose(p=[float(v) for v in center])
    if collision:
        builder.add_box_collision(pose=pose, half_size=half, density=density)
    builder.add_box_visual(pose=pose, half_size=half, material=color)


def _box_between(builder, lo, hi, color, collision: bool = True, origin=(0.0, 0.0, 0.0),
                 density: float = 1000.0) -> None:
    """Axis-aligned box from corner ``lo`` to corner ``hi`` (world), relative to ``origin``."""
    lo, hi, origin = np.asarray(lo, float), np.asarray(hi, float), np.asarray(origin, float)
    _box(builder, (lo + hi) / 2 - origin, ((hi - lo) / 2).tolist(), color, collision, density)


def build_floor_and_walls(scene, lay: SceneLayout):
    ground = build_ground(scene, floor_width=12)
    # the Fetch base and wheels never touch the floor (the base joints are virtual), as in MS-HAB
    ground.set_collision_group_bit(group=2, bit_idx=FETCH_WHEELS_COLLISION_BIT, bit=1)
    ground.set_collision_group_bit(group=2, bit_idx=FETCH_BASE_COLLISION_BIT, bit=1)
    b = scene.create_actor_builder()
    for lo, hi in [((2.8, -2.6, 0), (2.9, 2.6, 2.2)), ((-2.5, -2.6, 0), (-2.4, 2.6, 2.2)),
                   ((-2.5, 2.5, 0), (2.9, 2.6, 2.2)), ((-2.5, -2.6, 0), (2.9, -2.5, 2.2))]:
        _box_between(b, lo, hi, WALL)
    b.initial_pose = sapien.Pose()
    walls = b.build_static(name="walls")
    return ground, walls


def build_counter(scene, lay: SceneLayout):
    """Counter body (fixed root link) + drawer link on a prismatic joint sliding towards -x."""
    fx, cy, w, d, h = lay.counter_front_x, lay.counter_center_y, lay.counter_width, lay.counter_depth, lay.counter_height
    dz0, dz1 = lay.drawer_z
    dw = lay.drawer_width
    ab = scene.create_articulation_builder()
    body = ab.create_link_builder()
    body.set_name("counter_body")
    y0, y1, x1 = cy - w / 2, cy + w / 2, fx + d
    _box_between(body, (fx, y0, h - 0.04), (x1, y1, h), WHITE)  # top slab
    _box_between(body, (fx, y0, 0), (x1, cy - dw / 2 - 0.005, h - 0.04), WOOD)  # left of the drawer
    _box_between(body, (fx, cy + dw / 2 + 0.005, 0), (x1, y1, h - 0.04), WOOD)  # right of the drawer
    _box_between(body, (fx, cy - dw / 2 - 0.005, 0), (x1, cy + dw / 2 + 0.005, dz0 - 0.01), WOOD)  # below
    _box_between(body, (fx, cy - dw / 2 - 0.005, dz1 + 0.005), (x1, cy + dw / 2 + 0.005, h - 0.04), WOOD)
    _box_between(body, (fx + lay.drawer_depth + 0.02, cy - dw / 2, dz0 - 0.01), (x1, cy + dw / 2, dz1 + 0.005), WOOD)

    drawer = ab.create_link_builder(body)
    drawer.set_name("drawer")
    drawer.set_joint_name("drawer_joint")
    anchor = np.array([fx, cy, dz0])
    flip = [0.0, 0.0, 0.0, 1.0]  # joint x axis = world -x: positive travel pulls the drawer out
    drawer.set_joint_properties("prismatic", limits=[[0.0, lay.drawer_range]],
                                pose_in_parent=sapien.Pose(p=anchor.tolist(), q=flip),
                                pose_in_child=sapien.Pose(q=flip), friction=0.0, damping=20.0)
    dd, wy = lay.drawer_depth, dw / 2 - 0.005
    _box_between(drawer, (fx - 0.02, cy - wy - 0.004, dz0 - 0.004), (fx, cy + wy + 0.004, dz1 - 0.002), STEEL, origin=anchor)
    _box_between(drawer, (fx, cy - wy, dz0), (fx + dd, cy + wy, dz0 + 0.01), WOOD, origin=anchor)  # bottom
    _box_between(drawer, (fx, cy - wy, dz0), (fx + dd, cy - wy + 0.01, dz1 - 0.06), WOOD, origin=anchor)
    _box_between(drawer, (fx, cy + wy - 0.01, dz0), (fx + dd, cy + wy, dz1 - 0.06), WOOD, origin=anchor)
    _box_between(drawer, (fx + dd - 0.01, cy - wy, dz0), (fx + dd, cy + wy, dz1 - 0.06), WOOD, origin=anchor)
    _add_handle(drawer, lay, face_x=fx - 0.02, y=cy, z=lay.drawer_handle_z, origin=anchor)
    ab.initial_pose = sapien.Pose()
    art = ab.build(name="counter", fix_root_link=True)
    return art


def _add_handle(link, lay: SceneLayout, face_x: float, y: float, z: float, origin) -> None:
    """Horizontal bar (along y) at ``face_x - standoff`` held by two posts (all relative to ``origin``)."""
    t, L, s = lay.handle_half_thickness, lay.handle_half_length, lay.handle_standoff
    bx = face_x - s
    _box_between(link, (bx - t, y - L, z - t), (bx + t, y + L, z + t), DARK, origin=origin)
    for yy in (y - L + 0.008, y + L - 0.008):
        _box_between(link, (bx + t, yy - 0.007, z - 0.007), (face_x, yy + 0.007, z + 0.007), DARK, origin=origin)


def build_fridge(scene, lay: SceneLayout):
    """Fridge body (fixed root) with an open compartment over a shelf + door on a revolute joint about z."""
    fx, cy, w, d, h = lay.fridge_front_x, lay.fridge_center_y, lay.fridge_width, lay.fridge_depth, lay.fridge_height
    y0, y1, x1, wall = cy - w / 2, cy + w / 2, fx + d, 0.03
    ab = scene.create_articulation_builder()
    body = ab.create_link_builder()
    body.set_name("fridge_body")
    _box_between(body, (fx, y0, 0), (x1, y1, lay.shelf_z), WHITE)  # lower block, its top is the shelf
    _box_between(body, (fx, y0, lay.compartment_top_z), (x1, y1, h), WHITE)  # freezer block
    _box_between(body, (fx, y0, lay.shelf_z), (x1, y0 + wall, lay.compartment_top_z), WHITE)
    _box_between(body, (fx, y1 - wall, lay.shelf_z), (x1, y1, lay.compartment_top_z), WHITE)
    _box_between(body, (x1 - wall, y0, lay.shelf_z), (x1, y1, lay.compartment_top_z), WHITE)

    door = ab.create_link_builder(body)
    door.set_name("door")
    door.set_joint_name("door_joint")
    hx, hy = lay.fridge_hinge_xy
    hinge = np.array([hx, hy, 0.0])
    # joint x axis = world -z, so a positive angle swings the free edge towards -x (out, to the robot)
    axis_q = [float(np.cos(np.pi / 4)), 0.0, float(np.sin(np.pi / 4)), 0.0]
    door.set_joint_properties("revolute", limits=[[0.0, lay.door_range]],
                              pose_in_parent=sapien.Pose(p=hinge.tolist(), q=axis_q),
                              pose_in_child=sapien.Pose(q=axis_q), friction=0.0, damping=4.0)
    t = lay.door_thickness
    _box_between(door, (hx, y0 + 0.003, 0.02), (hx + t - 0.002, y1 - 0.002, h - 0.01), STEEL, origin=hinge,
                 density=150.0)  # ~7 kg door
    _add_handle(door, lay, face_x=hx, y=y0 + lay.fridge_handle_inset, z=lay.fridge_handle_z, origin=hinge)
    ab.initial_pose = sapien.Pose()
    return ab.build(name="fridge", fix_root_link=True)


def build_table(scene, lay: SceneLayout):
    fx, cy, d, w, h = lay.table_front_x, lay.table_center_y, lay.table_depth, lay.table_width, lay.table_height
    b = scene.create_actor_builder()
    _box_between(b, (fx - d, cy - w / 2, h - 0.04), (fx, cy + w / 2, h), WOOD)
    for lx in (fx - d + 0.03, fx - 0.07):
        for ly in (cy - w / 2 + 0.03, cy + w / 2 - 0.07):
            _box_between(b, (lx, ly, 0), (lx + 0.04, ly + 0.04, h - 0.04), WOOD)
    b.initial_pose = sapien.Pose()
    return b.build_static(name="table")


def _object_material(scene):
    return sapien.pysapien.physx.PhysxMaterial(static_friction=1.0, dynamic_friction=1.0, restitution=0.0)


def build_apple(scene, lay: SceneLayout):
    """Sphere with a small flat base (so it does not roll) and a stem; origin at the sphere centre."""
    r = lay.apple_radius
    b = scene.create_actor_builder()
    mat = _object_material(scene)
    b.add_sphere_collision(radius=r, material=mat, density=600)
    b.add_box_collision(pose=sapien.Pose(p=[0, 0, -r + 0.004]), half_size=[0.014, 0.014, 0.004], material=mat,
                        density=600)
    b.add_sphere_visual(radius=r, material=APPLE_RED)
    b.add_cylinder_visual(pose=sapien.Pose(p=[0, 0, r + 0.006], q=[0.7071068, 0, 0.7071068, 0]), radius=0.003,
                          half_length=0.008, material=STEM_GREEN)
    b.initial_pose = sapien.Pose(p=[0, 0, 5])
    return b.build(name="apple")


def build_bowl(scene, lay: SceneLayout):
    """Bowl: solid cylinder collision (robust contacts), a hollow-looking visual; origin at the centre."""
    r, hh = lay.bowl_radius, lay.bowl_height / 2
    b = scene.create_actor_builder()
    up = [0.7071068, 0, 0.7071068, 0]  # cylinder axis (x) -> z
    b.add_cylinder_collision(pose=sapien.Pose(q=up), radius=r, half_length=hh, material=_object_material(scene),
                             density=400)
    b.add_cylinder_visual(pose=sapien.Pose(p=[0, 0, -hh + 0.005], q=up), radius=r * 0.8, half_length=0.005,
                          material=BOWL_BLUE)
    n = 16
    for k in range(n):
        a = 2 * np.pi * k / n
        q = [float(np.cos(a / 2)), 0.0, 0.0, float(np.sin(a / 2))]
        b.add_box_visual(pose=sapien.Pose(p=[float(r * 0.95 * np.cos(a)), float(r * 0.95 * np.sin(a)), 0.0], q=q),
                         half_size=[0.004, r * np.pi / n * 1.05, hh], material=BOWL_BLUE)
    b.initial_pose = sapien.Pose(p=[0, 0, 5])
    return b.build(name="bowl")


def build_goal_marker(scene, radius: float, name: str):
    """Visual-only green sphere (hidden from the robot cameras by the env)."""
    b = scene.create_actor_builder()
    b.add_sphere_visual(radius=radius, material=sapien.render.RenderMaterial(base_color=[0.1, 0.9, 0.1, 0.4]))
    b.initial_pose = sapien.Pose(p=[0, 0, -5])
    return b.build_kinematic(name=name)
