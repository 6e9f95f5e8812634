"""Pick-and-place from a BDDL goal: which object, where to, how to grasp it, the script.

One script serves every pick-and-place task of libero_object, libero_spatial and
libero_goal; what differs between tasks (object, destination, grasp type, heights) is
read from the goal predicate and the scene's geometry, never from the task id.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from t2s import T2SError
from t2s.envs.experts import primitives as P
from t2s.envs.experts.control import Servo, yaw_to_align
from t2s.envs.experts.scene import Predicate, Scene

MAX_ACROSS_WIDTH = 0.07  # the open Panda hand spans ~8 cm
APPROACH_HEIGHT = 0.10  # pre-grasp pose above the grasp point
LIFT_CLEARANCE = 0.06  # object bottom above the destination's top while carrying
RIM_INSET = 0.012  # rim grasp: fingers straddle the wall this far inside the outer radius
RIM_DEPTH = 0.02  # ... and this far below the rim
FINGER_REACH = 0.035  # how far below an object's top an across grasp may hold it
FINGERTIP_CLEARANCE = 0.012  # grip site above the support: fingertips must not scrape it
HAND_CLEARANCE = 0.03  # the hand passes this far above neighbours while carrying
SWEEP_CELL = 0.01  # grid (m) the hand's underside is swept on along the carry path
GRASP_RETRIES = 2  # re-grasps when the object did not come up
PICK_ATTEMPTS = 2  # whole picks when the object slipped out while carried


@dataclass(frozen=True)
class PickPlaceGoal:
    """``obj`` goes ``relation`` (``in``/``on``) ``dest`` (an object or a region site)."""

    obj: str
    relation: str
    dest: str


@dataclass(frozen=True)
class Grasp:
    point: np.ndarray  # grip-site position at the grasp
    yaw: float  # hand yaw relative to the servo's base orientation
    kind: str  # "across" or "rim"


def pick_place_goal(scene: Scene, pred: Predicate) -> PickPlaceGoal | None:
    """The pick-and-place reading of a goal predicate, or None if it needs another skill.

    Pick-and-place: ``On x <object>``, ``On x <fixture surface site>``, ``In x <region of
    a movable container>`` (the basket). Regions inside fixtures (drawers) and table
    regions (push targets) are left to the articulated experts.
    """
    if pred.name not in ("on", "in") or len(pred.args) != 2:
        return None
    obj, dest = pred.args
    if obj not in scene.movable_objects():
        return None
    if not scene.is_site(dest):
        return PickPlaceGoal(obj, pred.name, dest)
    parent = scene.site_parent(dest)
    if parent is None:
        return None
    if pred.name == "on" and scene.is_fixture(parent):
        return PickPlaceGoal(obj, "on", dest)
    if pred.name == "in" and parent in scene.movable_objects():
        return PickPlaceGoal(obj, "in", dest)
    return None


# -- destination geometry -------------------------------------------------------------
@dataclass(frozen=True)
class Drop:
    """Where the held object goes down: its body over ``xy(scene)``, its bottom to ``surface``."""

    dest: str
    fixed_xy: np.ndarray | None  # a point searched in a region; None: follow ``dest`` live
    surface: float  # height the object's bottom lands on
    clear: float  # top of the receiving body, to pass over with LIFT_CLEARANCE

    def xy(self, scene: Scene) -> np.ndarray:
        """A destination object may still move (a nudged plate): track it, not a copy."""
        return self.fixed_xy if self.fixed_xy is not None else scene.pos(self.dest)[:2]


def _support_body(scene: Scene, dest: str) -> str:
    """The body whose surface receives the object (a region's parent, or the object)."""
    if not scene.is_site(dest):
        return dest
    parent = scene.site_parent(dest)
    if parent is None:
        raise T2SError(f"region {dest!r} belongs to no body: there is no surface to place on")
    return parent


def _surface(scene: Scene, support: str, xy: np.ndarray, top: float) -> float | None:
    return scene.surface_below(xy, top + 0.05, only=support)


def _region_drop_xy(scene: Scene, goal: PickPlaceGoal, top: float) -> np.ndarray:
    """The most interior point where the object, set down upright, satisfies ``On x region``.

    LIBERO's ``under`` test bounds the object's body position in the region site's frame;
    sloped or slotted supports (the wine rack) make the site centre itself a bad spot, so
    a grid around it is cast onto the support and the valid cell farthest from any
    invalid one (or the grid's edge) wins.
    """
    region = scene.raw.object_sites_dict[goal.dest]
    support = _support_body(scene, goal.dest)
    centre, mat = scene.site_pos(goal.dest), scene.site_mat(goal.dest)
    above = scene.body_pos(goal.obj)[2] - scene.footprint(goal.obj).bottom
    offsets = np.arange(-0.08, 0.0801, 0.01)
    valid = np.zeros((offsets.size + 2, offsets.size + 2), dtype=bool)  # False border
    for i, dx in enumerate(offsets):
        for j, dy in enumerate(offsets):
            xy = centre[:2] + [dx, dy]
            z = _surface(scene, support, xy, top)
            valid[i + 1, j + 1] = z is not None and bool(region.under(centre, mat, [*xy, z + above]))
    if not valid.any():
        return centre[:2]
    cells, bad = np.argwhere(valid), np.argwhere(~valid)
    depth = np.min(np.linalg.norm(cells[:, None, :] - bad[None, :, :], axis=2), axis=1)
    i, j = cells[int(np.argmax(depth))] - 1
    return centre[:2] + [offsets[i], offsets[j]]


def plan_drop(scene: Scene, goal: PickPlaceGoal) -> Drop:
    """Drop point from the goal: region sites by search, objects and containers by centre."""
    support = _support_body(scene, goal.dest)
    top = scene.footprint(support).top
    region = scene.is_site(goal.dest) and goal.relation == "on"
    fixed = _region_drop_xy(scene, goal, top) if region else None
    xy = fixed if fixed is not None else scene.pos(goal.dest)[:2]
    surface = _surface(scene, support, xy, top)
    if surface is None:
        surface = scene.footprint(support).bottom
    return Drop(dest=goal.dest, fixed_xy=fixed, surface=surface, clear=top)


# -- grasp planning ---------------------------------------------------------------------
CLUTTER_SPACING = 0.01  # grid through neighbours' collision boxes when scoring grasps


def _neighbour_points(scene: Scene, obj: str) -> np.ndarray:
    others = [n for n in scene.raw.obj_body_id if n != obj]
    return np.concatenate([scene.collision_points(n, CLUTTER_SPACING) for n in others])


def _count_in_box(points: np.ndarray, center: np.ndarray, axis: np.ndarray,
                  half_along: float, half_across: float, z_min: float) -> int:
    rel = points[:, :2] - center
    along = np.abs(rel @ axis)
    across = np.abs(rel @ np.array([-axis[1], axis[0]]))
    return int(np.sum((along < half_along) & (across < half_across) & (points[:, 2] > z_min)))


def _clutter(points: np.ndarray, point: np.ndarray, axis: np.ndarray) -> int:
    """Neighbour points the open fingers (and the hand above them) would sweep into."""
    fingers = sum(
        _count_in_box(points, point[:2] + s * 0.045 * axis, axis, 0.015, 0.015, point[2] - 0.01)
        for s in (-1.0, 1.0)
    )
    hand = _count_in_box(points, point[:2], axis, 0.11, 0.035, point[2] + 0.045)
    return fingers + hand


def _rim_point(points: np.ndarray, centre: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Rim grasp point in direction ``axis``: just inside and below the wall's top there.

    Read from the bowl's own geometry in that direction, so a bowl resting tilted (in a
    drawer, against a wall) is grasped where its rim really is.
    """
    rel = points[:, :2] - centre
    radial = rel @ axis
    sector = (radial > 0) & (np.abs(rel @ np.array([-axis[1], axis[0]])) < 0.25 * radial)
    top = points[sector][np.argmax(points[sector, 2])]
    reach = float(radial[sector].max())
    return np.array([*(centre + (reach - RIM_INSET) * axis), top[2] - RIM_DEPTH])


def plan_grasp(scene: Scene, servo: Servo, obj: str) -> Grasp:
    """Across grasp for narrow objects, rim grasp for wide bowls; least cluttered side."""
    fp = scene.footprint(obj)
    points = _neighbour_points(scene, obj)
    candidates: list[tuple[float, Grasp]] = []
    if fp.width <= MAX_ACROSS_WIDTH:
        z = max(fp.bottom + max(0.5 * fp.height, FINGERTIP_CLEARANCE), fp.top - FINGER_REACH)
        point = np.array([*fp.center, z])
        for turn in np.deg2rad([0.0, 90.0]):
            c, s = np.cos(turn), np.sin(turn)
            axis = np.array([c * fp.axis[0] - s * fp.axis[1], s * fp.axis[0] + c * fp.axis[1]])
            span = fp.width if turn == 0.0 else fp.length
            if span > MAX_ACROSS_WIDTH:
                continue
            yaw = yaw_to_align(scene, servo.base, axis)
            score = _clutter(points, point, axis) + 0.5 * abs(yaw) + 20.0 * span
            candidates.append((score, Grasp(point, yaw, "across")))
    else:
        rim = scene.collision_points(obj, CLUTTER_SPACING)
        for phi in np.deg2rad(np.arange(0.0, 360.0, 15.0)):
            axis = np.array([np.cos(phi), np.sin(phi)])
            point = _rim_point(rim, fp.center, axis)
            yaw = yaw_to_align(scene, servo.base, axis)
            score = _clutter(points, point, axis) + 0.5 * abs(yaw)
            candidates.append((score, Grasp(point, yaw, "rim")))
    return min(candidates, key=lambda c: c[0])[1]


# -- the script -------------------------------------------------------------------------
def grasp_object(scene: Scene, servo: Servo, obj: str) -> P.Plan:
    """Approach, descend, close, lift a little; retry while the object did not come up."""
    for _ in range(GRASP_RETRIES + 1):
        grasp = plan_grasp(scene, servo, obj)
        servo.yaw = grasp.yaw
        above = grasp.point + np.array([0.0, 0.0, APPROACH_HEIGHT])
        yield from P.move_to(servo, above, tol=0.01, max_steps=150)
        yield from P.descend(servo, grasp.point, max_steps=60)
        yield from P.close(servo)
        bottom = scene.footprint(obj).bottom
        yield from P.move_to(servo, scene.grip_pos() + np.array([0, 0, 0.05]), tol=0.01, max_steps=30)
        if scene.footprint(obj).bottom > bottom + 0.03 and held(scene, obj):
            return True
        yield from P.open_(servo)
        yield from P.retreat(servo, 0.06)
    return False


def _path_top(scene: Scene, obj: str, start: np.ndarray, end: np.ndarray) -> float:
    """Highest neighbour point within reach of the held object along the carry path.

    Carrying only above the destination's top would drag a bowl lifted out of a drawer
    through the drawer's wall; the whole corridor from pick to place has to be cleared.
    """
    fp = scene.footprint(obj)
    reach = max(fp.width, fp.length) / 2 + 0.03
    points = _neighbour_points(scene, obj)
    seg = end - start
    t = np.clip((points[:, :2] - start) @ seg / max(seg @ seg, 1e-9), 0.0, 1.0)
    dist = np.linalg.norm(points[:, :2] - (start + t[:, None] * seg), axis=1)
    near = dist < reach
    return float(points[near, 2].max()) if near.any() else -np.inf


def _hand_underside(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """The hand's lowest point per SWEEP_CELL cell, relative to the grip site.

    Returns the grid's origin cell and the heights (+inf where the hand is not), grown by
    one cell each way as a margin for the servo's wobble along the path.
    """
    rel = scene.gripper_points(SWEEP_CELL) - scene.grip_pos()
    cells = np.floor(rel[:, :2] / SWEEP_CELL).astype(int)
    origin = cells.min(axis=0) - 1
    idx = cells - origin
    low = np.full(tuple(idx.max(axis=0) + 2), np.inf)  # an empty border for the growth
    np.minimum.at(low, (idx[:, 0], idx[:, 1]), rel[:, 2])
    grown = low.copy()
    for shift in ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)):
        grown = np.minimum(grown, np.roll(low, shift, axis=(0, 1)))
    return origin, grown


def _hand_floor(scene: Scene, obj: str, start: np.ndarray, end: np.ndarray) -> float:
    """Lowest grip-site height at which the hand clears every neighbour on the carry path.

    The Panda hand is ~20 cm long along its closing axis and its palm is only ~6 cm above
    the grip site, so holding a bowl by its rim it overhangs neighbours the object's own
    corridor (:func:`_path_top`) never sees: a cabinet beside the plate caught the palm and
    the arm jammed against it. The hand's underside, in the orientation it carries in, is
    swept along the straight line from ``start`` to ``end`` (grip-site xy).
    """
    origin, under = _hand_underside(scene)
    points = _neighbour_points(scene, obj)
    steps = int(np.ceil(np.linalg.norm(end - start) / SWEEP_CELL)) + 1
    need = -np.inf
    for t in np.linspace(0.0, 1.0, steps):
        idx = np.floor((points[:, :2] - (start + t * (end - start))) / SWEEP_CELL).astype(int) - origin
        inside = np.all((idx >= 0) & (idx < under.shape), axis=1)
        if inside.any():
            need = max(need, float(np.max(points[inside, 2] - under[idx[inside, 0], idx[inside, 1]])))
    return need + HAND_CLEARANCE


def held(scene: Scene, obj: str) -> bool:
    return scene.gripper_touches(obj)


def carry_and_place(scene: Scene, servo: Servo, goal: PickPlaceGoal, drop: Drop) -> P.Plan:
    """Lift clear of the path, bring the object's body over the drop point, lower, release.

    Returns False if the object slipped out of the hand on the way (the caller re-grasps).
    """
    grip, body = scene.grip_pos(), scene.body_pos(goal.obj)
    held_below = grip[2] - scene.footprint(goal.obj).bottom
    top = max(drop.clear, _path_top(scene, goal.obj, body[:2], drop.xy(scene)))
    hand = _hand_floor(scene, goal.obj, grip[:2], drop.xy(scene) + grip[:2] - body[:2])
    carry_z = max(top + LIFT_CLEARANCE + held_below, hand, grip[2])
    yield from P.move_to(servo, np.array([*scene.grip_pos()[:2], carry_z]), tol=0.02, max_steps=60)
    offset = scene.grip_pos()[:2] - scene.body_pos(goal.obj)[:2]  # how the hand holds it

    def over_drop() -> np.ndarray:
        return np.array([*(drop.xy(scene) + offset), carry_z])

    yield from P.move_to(servo, over_drop, tol=0.01, max_steps=150)
    if not held(scene, goal.obj):
        return False
    held_below = scene.grip_pos()[2] - scene.footprint(goal.obj).bottom
    low = over_drop()
    low[2] = drop.surface + 0.01 + held_below
    yield from P.descend(servo, low, max_steps=80, max_speed=0.5)
    yield from P.open_(servo)
    yield from P.retreat(servo, 0.08)
    return True


def pick_and_place(scene: Scene, servo: Servo, goal: PickPlaceGoal) -> P.Plan:
    drop = plan_drop(scene, goal)  # planned before the object is lifted off its support
    for _ in range(PICK_ATTEMPTS):
        if not (yield from grasp_object(scene, servo, goal.obj)):
            return False
        if (yield from carry_and_place(scene, servo, goal, drop)):
            return True
        yield from P.open_(servo)
        yield from P.retreat(servo, 0.06)
    return False
