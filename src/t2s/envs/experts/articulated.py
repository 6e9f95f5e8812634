"""Experts for goals that are not a plain pick-and-place: drawers, knobs, pushes.

The skill comes from the BDDL goal predicate, never from the task id:

- ``Open <region of a drawer>``: pull the drawer's handle (:func:`pull_handle`);
- ``Turnon <fixture with a hinge>``: grasp the knob and twist it (:func:`turn_knob`);
- ``On <dish> <table region>``: drag a plate there along the table (:func:`push_to`);
- ``In <object> <region of a drawer>``: open that drawer if it is closed, then reuse the
  pick-and-place script of :mod:`t2s.envs.experts.pick_place` to put the object inside.

Geometry (joint axes, handle bars, knob ridges, object radii) is read from the simulator,
so a cabinet placed or turned differently, or another drawer, needs no new code.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from t2s import T2SError
from t2s.envs.experts import primitives as P
from t2s.envs.experts.control import Servo, yaw_to_align
from t2s.envs.experts.scene import Predicate, Scene

_BOX = 6  # mujoco.mjtGeom.mjGEOM_BOX
HANDLE_TILT = np.deg2rad(12.0)  # approach slightly downward: the long hand clears the table
HANDLE_STANDOFF = 0.07  # pre-grasp distance from the handle along the approach axis
HANDLE_RAISE = 0.003  # grasp a little above the bar's centre (more table clearance)
OVERHANG_MARGIN = 0.06  # hand and wrist room around an object, against an open drawer
SAFE_LIFT = 0.08  # hand height above the handle while it turns to face the drawer
KNOB_DEPTH = 0.02  # how far below the knob ridge's top the fingers hold it
KNOB_OVERSHOOT = 0.3  # rad beyond the "on" threshold the knob is turned to
DISH_MAX_HEIGHT = 0.04  # pushable dishes (plates) are lower than this ...
DISH_MIN_WIDTH = 0.09  # ... and wider than this (the open hand spans ~8 cm)
PUSH_HEIGHT = 0.02  # grip site above the dish's bottom: fingertips just over its floor
PUSH_TRAVEL = 0.1  # hand height above the push height while it moves over the dish
PUSH_ESCAPE = 0.6  # fingers this far (x radius) from the dish's centre have left it
PUSH_RETRIES = 2
PUSH_TOL = 0.008  # object centre within this of a waypoint ends a push segment
PUSH_STEP = 0.012  # how far ahead of the hand each push action aims (sets the pace)
PUSH_CLEARANCE = 0.02  # gap to neighbours beyond which a push path counts as safe
PUSH_REACH = 0.765  # farthest a dish is dragged from the robot's base (xy, metres)
PUSH_DETOURS = (-0.06, -0.04, -0.02, 0.02, 0.04, 0.06)  # sidesteps a detour path may take


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


# -- drawers ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Drawer:
    """A sliding drawer found from one of its region sites."""

    qpos_addr: int
    open_q: float  # the joint value the pull aims for (the open end of LIBERO's range)
    open_sign: float  # +1 if opening increases the joint value, -1 if it decreases it
    pull_dir: np.ndarray  # world direction the handle moves when the drawer opens
    handle: np.ndarray  # world centre of the handle bar

    def q(self, scene: Scene) -> float:
        return float(scene.sim.data.qpos[self.qpos_addr])

    def opened(self, scene: Scene, margin: float = 0.0) -> bool:
        return self.open_sign * (self.q(scene) - self.open_q) >= -margin


def find_drawer(scene: Scene, region: str) -> Drawer | None:
    """The drawer a region belongs to, or None if the region does not slide."""
    site = scene.raw.object_sites_dict[region]
    if not site.joints or site.parent_name is None:
        return None
    m, d = scene.sim.model, scene.sim.data
    jid = m.joint_name2id(site.joints[0])
    if m.jnt_type[jid] != 2:  # mjJNT_SLIDE
        return None
    art = scene.raw.get_object(site.parent_name).object_properties["articulation"]
    open_r, close_r = art["default_open_ranges"], art["default_close_ranges"]
    sign = float(np.sign(np.mean(open_r) - np.mean(close_r)))
    pull_dir = sign * d.xaxis[jid].copy()
    body = m.site_bodyid[m.site_name2id(region)]
    bars = [g for g in range(m.ngeom) if m.geom_bodyid[g] == body and m.geom_type[g] == _BOX
            and m.geom_contype[g]]
    bar = max(bars, key=lambda g: d.geom_xpos[g] @ pull_dir)  # what sticks out furthest
    return Drawer(
        qpos_addr=int(m.jnt_qposadr[jid]),
        open_q=float(min(open_r) if sign < 0 else max(open_r)),
        open_sign=sign,
        pull_dir=pull_dir,
        handle=d.geom_xpos[bar].copy(),
    )


def facing(approach: np.ndarray) -> np.ndarray:
    """Grip-site orientation pointing the fingers along ``approach``, closing vertically.

    Columns are the grip site's axes: x (finger closing axis), y, z (approach).
    """
    z = _unit(approach)
    x = _unit(np.cross(z, np.cross(np.array([0.0, 0.0, -1.0]), z)))
    return np.column_stack([x, np.cross(z, x), z])


def pull_handle(scene: Scene, servo: Servo, region: str) -> P.Plan:
    """Grasp a drawer's handle bar from the front and pull until the drawer is open.

    The Panda hand is 20 cm long along the finger-closing axis; the fingers close
    vertically around the bar, and the approach tilts down a little so the lower end of
    the hand stays above whatever stands on the table in front of the cabinet.
    """
    drawer = find_drawer(scene, region)
    if drawer is None:
        raise T2SError(f"region {region!r} is not part of a sliding drawer")
    flat = np.array([drawer.pull_dir[0], drawer.pull_dir[1], 0.0])
    approach = _unit(-_unit(flat) * np.cos(HANDLE_TILT) + np.array([0, 0, -np.sin(HANDLE_TILT)]))
    grasp = drawer.handle + np.array([0.0, 0.0, HANDLE_RAISE])
    pre = grasp - approach * HANDLE_STANDOFF
    top, home = servo.base, scene.grip_pos()
    yield from P.move_to(servo, pre + np.array([0, 0, SAFE_LIFT]), tol=0.02, max_steps=150)
    servo.base, servo.yaw = facing(approach), 0.0
    yield from P.move_to(servo, pre + np.array([0, 0, SAFE_LIFT]), tol=0.02, max_steps=80)
    if not (yield from P.move_to(servo, pre, tol=0.01, max_steps=100)):
        return False
    yield from P.move_to(servo, grasp, tol=0.006, max_steps=80, max_speed=0.5)
    yield from P.close(servo, 15)
    servo.clear_history()
    for step in range(150):
        if drawer.opened(scene) or (step > 10 and servo.stalled()):
            break
        yield servo.action(scene.grip_pos() + 0.03 * drawer.pull_dir)
    yield from P.open_(servo, 10)
    back = scene.grip_pos() - approach * HANDLE_STANDOFF
    yield from P.move_to(servo, back, tol=0.015, max_steps=40)
    yield from P.move_to(servo, back + np.array([0, 0, SAFE_LIFT]), tol=0.02, max_steps=40)
    servo.base = top  # turn back top-down on the way home, where the next skill starts
    yield from P.move_to(servo, home, tol=0.02, max_steps=100)
    return drawer.opened(scene, margin=0.01)


# -- knobs -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Knob:
    """A hinged knob of a fixture (the stove's), with its raised ridge."""

    qpos_addr: int
    axis_sign: float  # +1 if the hinge turns counter-clockwise seen from above
    center: np.ndarray  # hinge anchor (world)
    ridge_axis: np.ndarray  # (2,) long horizontal direction of the ridge
    ridge_top: float

    def q(self, scene: Scene) -> float:
        return float(scene.sim.data.qpos[self.qpos_addr])


def find_knob(scene: Scene, fixture: str) -> Knob:
    """The fixture's hinge and the ridge standing up on it, from its collision boxes."""
    m, d = scene.sim.model, scene.sim.data
    hinges = [j for j in scene.raw.get_object(fixture).joints
              if m.jnt_type[m.joint_name2id(j)] == 3]  # mjJNT_HINGE
    if not hinges:
        raise T2SError(f"fixture {fixture!r} has no hinge to turn")
    jid = m.joint_name2id(hinges[0])
    body = m.jnt_bodyid[jid]
    geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == body and m.geom_type[g] == _BOX
             and m.geom_contype[g]]
    corners = []
    for g in geoms:
        signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
        corners.append((signs * m.geom_size[g]) @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g])
    pts = np.concatenate(corners)
    top = pts[:, 2].max()
    ridge = pts[pts[:, 2] > top - 0.02, :2]  # the part that stands up: what fingers hold
    u = np.linalg.svd(ridge - ridge.mean(0), full_matrices=False)[2][0]
    return Knob(
        qpos_addr=int(m.jnt_qposadr[jid]),
        axis_sign=float(np.sign(d.xaxis[jid][2])),
        center=d.xanchor[jid].copy(),
        ridge_axis=_unit(u),
        ridge_top=float(top),
    )


def turn_knob(scene: Scene, servo: Servo, fixture: str) -> P.Plan:
    """Grasp the knob's ridge across its narrow side and twist the hand about the hinge."""
    knob = find_knob(scene, fixture)
    art = scene.raw.get_object(fixture).object_properties["articulation"]
    goal_q = min(art["default_turnon_ranges"]) + KNOB_OVERSHOOT
    across = np.array([-knob.ridge_axis[1], knob.ridge_axis[0]])
    servo.yaw = yaw_to_align(scene, servo.base, across)
    grasp = np.array([*knob.center[:2], knob.ridge_top - KNOB_DEPTH])
    yield from P.move_to(servo, grasp + np.array([0, 0, 0.08]), tol=0.01, max_steps=150)
    yield from P.descend(servo, grasp, max_steps=60, max_speed=0.5)
    yield from P.close(servo, 15)
    for _ in range(3):  # the fingers may slip on the ridge: twist on by what is missing
        missing = goal_q - knob.q(scene)
        if missing < KNOB_OVERSHOOT / 2:
            break
        yield from P.turn_to(servo, servo.yaw + knob.axis_sign * missing, max_steps=60)
    yield from P.open_(servo, 10)
    yield from P.retreat(servo, 0.08)
    return knob.q(scene) >= min(art["default_turnon_ranges"])


# -- pushing ---------------------------------------------------------------------------
def _obstacles(scene: Scene, obj: str) -> np.ndarray:
    """xy points of every other body standing low enough for ``obj`` to bump into."""
    fp = scene.footprint(obj)
    clouds = []
    for name in scene.raw.obj_body_id:
        if name == obj:
            continue
        pts = scene.collision_points(name)
        if pts[:, 2].min() < fp.top + 0.01:
            clouds.append(pts[:, :2])
    return np.concatenate(clouds) if clouds else np.zeros((0, 2))


def _clearance(obstacles: np.ndarray, path: list[np.ndarray], radius: float) -> float:
    """Smallest gap between a disc of ``radius`` swept along ``path`` and the obstacles."""
    if len(obstacles) == 0:
        return np.inf
    samples = []
    for a, b in zip(path[:-1], path[1:]):
        n = max(2, int(np.linalg.norm(b - a) / 0.01) + 1)
        samples.append(a + np.linspace(0.0, 1.0, n)[:, None] * (b - a))
    centres = np.concatenate(samples)
    gaps = np.linalg.norm(obstacles[None, :, :] - centres[:, None, :], axis=2)
    return float(gaps.min() - radius)


def _candidate_paths(start: np.ndarray, aim: np.ndarray) -> list[list[np.ndarray]]:
    """Straight, L-shaped (x or y first) and detour (sidestep, go, come back) paths."""
    paths = [[start, aim], [start, np.array([aim[0], start[1]]), aim],
             [start, np.array([start[0], aim[1]]), aim]]
    for step in PUSH_DETOURS:
        x, y = start[0] + step, start[1] + step
        paths.append([start, np.array([x, start[1]]), np.array([x, aim[1]]), aim])
        paths.append([start, np.array([start[0], y]), np.array([aim[0], y]), aim])
    return paths


def plan_push(scene: Scene, obj: str, region: str) -> list[np.ndarray]:
    """Waypoints (xy) for the object's centre into the region.

    The aim point and the path are chosen together to keep the object clear of its
    neighbours (a pushed plate that hits a box shoves it along, or jams it against the
    stove), then short, with few legs, and central. Paths stay within ``PUSH_REACH`` of
    the robot's base: farther out the stretched arm sags and turns the hand poorly.
    """
    fp = scene.footprint(obj)
    radius = max(fp.width, fp.length) / 2
    start = scene.body_pos(obj)[:2]
    centre, half = scene.site_pos(region)[:2], scene.site_size(region)[:2] - 0.01
    obstacles = _obstacles(scene, obj)
    base = scene.sim.data.get_body_xpos(scene.raw.robots[0].robot_model.root_body)[:2]
    best, best_score = [centre], -np.inf
    for dx in np.linspace(-half[0], half[0], 7):
        for dy in np.linspace(-half[1], half[1], 7):
            aim = centre + np.array([dx, dy])
            for path in _candidate_paths(start, aim):
                if max(np.linalg.norm(p - base) for p in path) > PUSH_REACH:
                    continue  # the arm is nearly stretched out there, at table height
                length = sum(np.linalg.norm(b - a) for a, b in zip(path[:-1], path[1:]))
                clear = min(_clearance(obstacles, path, radius), PUSH_CLEARANCE)
                score = float(10.0 * clear - 0.1 * length - 0.2 * np.linalg.norm(aim - centre)
                              - 0.01 * len(path))
                if score > best_score:
                    best, best_score = path[1:], score
    return [p for p, prev in zip(best, [start, *best]) if np.linalg.norm(p - prev) > PUSH_TOL]


def is_dish(scene: Scene, obj: str) -> bool:
    """Low and wider than the open hand: a plate, pushed by its rim rather than grasped."""
    fp = scene.footprint(obj)
    return fp.height < DISH_MAX_HEIGHT and min(fp.width, fp.length) > DISH_MIN_WIDTH


def _push_leg(scene: Scene, servo: Servo, obj: str, waypoint: np.ndarray, height: float,
              radius: float) -> P.Plan:
    """One straight leg: fingers down inside the dish, then drag it to ``waypoint``.

    The fingers close across the leg's direction, so both touch the rim (a finger pushing
    alone rides up its slope) and the long hand's ends stay clear of what the dish passes.
    Returns False if the fingers left the dish before it arrived.
    """
    d = _unit(waypoint - scene.body_pos(obj)[:2])
    servo.yaw = yaw_to_align(scene, servo.base, np.array([-d[1], d[0]]))
    inside = np.array([*scene.body_pos(obj)[:2], height])
    above = inside + np.array([0.0, 0.0, PUSH_TRAVEL])
    above[2] = max(above[2], scene.grip_pos()[2])
    yield from P.move_to(servo, above, tol=0.01, max_steps=150)
    yield from P.descend(servo, inside, max_steps=60, max_speed=0.5)
    arrived = False
    for _ in range(150):
        centre = scene.body_pos(obj)[:2]
        rest = waypoint - centre
        arrived = bool(np.linalg.norm(rest) < PUSH_TOL)
        if arrived or np.linalg.norm(scene.grip_pos()[:2] - centre) > PUSH_ESCAPE * radius:
            break
        step = _unit(rest) * min(PUSH_STEP, float(np.linalg.norm(rest)) + 0.004)
        yield servo.action(np.array([*(scene.grip_pos()[:2] + step), height]), max_speed=0.5)
    yield from P.retreat(servo, 0.06)
    return arrived


def push_to(scene: Scene, servo: Servo, obj: str, region: str) -> P.Plan:
    """Push a flat dish along the table, via :func:`plan_push`'s waypoints, into ``region``.

    The open fingers go down *inside* the rim and the hand drags the dish along: the
    rim cages the fingers, so the dish cannot slip away sideways, and the hand stays
    over the dish instead of reaching around it (next to a cabinet, the arm would hit
    it). A leg whose fingers slipped out is started again from where the dish is.
    """
    fp = scene.footprint(obj)
    radius = max(fp.width, fp.length) / 2
    for waypoint in plan_push(scene, obj, region):
        for _ in range(PUSH_RETRIES + 1):
            if (yield from _push_leg(scene, servo, obj, waypoint, fp.bottom + PUSH_HEIGHT, radius)):
                break
    centre, half = scene.site_pos(region)[:2], scene.site_size(region)[:2]
    return bool(np.all(np.abs(scene.body_pos(obj)[:2] - centre) < half))


# -- goal -> skills --------------------------------------------------------------------
def _overhung(scene: Scene, drawer: Drawer, region: str, obj: str) -> bool:
    """Whether ``obj`` stands where the drawer, once open, would hang over it.

    The hand that grasps it there, and the wrist above, would hit the open drawer.
    """
    m, d = scene.sim.model, scene.sim.data
    body = m.site_bodyid[m.site_name2id(region)]
    geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == body and m.geom_contype[g]]
    xy = d.geom_xpos[geoms, :2]
    travel = abs(drawer.open_q - drawer.q(scene)) * drawer.pull_dir[:2]
    lo = np.minimum(xy.min(0), xy.min(0) + travel)
    hi = np.maximum(xy.max(0), xy.max(0) + travel)
    fp = scene.footprint(obj)
    reach = max(fp.width, fp.length) / 2 + OVERHANG_MARGIN
    return bool(np.all(fp.center > lo - reach) and np.all(fp.center < hi + reach))


def _staging_site(scene: Scene, region: str) -> str | None:
    """A fixed surface of the drawer's own fixture (the cabinet's top) to park an object on."""
    parent = scene.site_parent(region)
    for name, site in scene.raw.object_sites_dict.items():
        if name != region and site.parent_name == parent and not site.joints:
            return name
    return None


def _put_in_drawer(obj: str, region: str) -> P.Script:
    """Open the drawer if needed, then pick-and-place ``obj`` into it.

    An object standing in front of the drawer would end up under it: it is first parked
    on the fixture's top (the pick-and-place of "put the bowl on top of the cabinet"),
    so that neither grasp has the open drawer in the way.
    """
    from t2s.envs.experts.pick_place import PickPlaceGoal, pick_and_place

    def skill(scene: Scene, servo: Servo) -> P.Plan:
        drawer = find_drawer(scene, region)
        assert drawer is not None, f"{region} slides: skill_for gave it this skill"
        if not drawer.opened(scene, margin=0.01):
            park = _staging_site(scene, region)
            if park is not None and _overhung(scene, drawer, region, obj):
                if not (yield from pick_and_place(scene, servo, PickPlaceGoal(obj, "on", park))):
                    return False
            if not (yield from pull_handle(scene, servo, region)):
                return False
        return (yield from pick_and_place(scene, servo, PickPlaceGoal(obj, "in", region)))

    return skill


def skill_for(scene: Scene, pred: Predicate) -> P.Script | None:
    """The skill that makes one goal predicate true, or None if none here fits."""
    args = pred.args
    if pred.name == "open" and len(args) == 1 and scene.is_site(args[0]):
        if find_drawer(scene, args[0]) is not None:
            return lambda sc, sv: pull_handle(sc, sv, args[0])
    if pred.name == "turnon" and len(args) == 1:
        return lambda sc, sv: turn_knob(sc, sv, args[0])
    if pred.name == "on" and len(args) == 2 and scene.is_site(args[1]):
        if (scene.site_parent(args[1]) is None and args[0] in scene.movable_objects()
                and is_dish(scene, args[0])):
            return lambda sc, sv: push_to(sc, sv, args[0], args[1])
    if pred.name == "in" and len(args) == 2 and scene.is_site(args[1]):
        if find_drawer(scene, args[1]) is not None:
            return _put_in_drawer(args[0], args[1])
    return None


def articulated_script(scene: Scene) -> tuple[P.Script, str]:
    """One skill per goal predicate of the scene's task, in order; and the script's name."""
    env = scene.env
    goal = scene.goal()
    skills = [skill for p in goal if (skill := skill_for(scene, p)) is not None]
    if not skills or len(skills) < len(goal):
        task = env.task
        raise T2SError(
            f"no scripted expert for {task.suite} task {task.task_id} ({task.language!r}): "
            f"goal {[(p.name, *p.args) for p in goal]} needs a skill t2s does not have"
        )

    def script(sc: Scene, sv: Servo) -> P.Plan:
        for skill in skills:
            if not (yield from skill(sc, sv)):
                return False
        return True

    return script, " + ".join(f"{p.name}({', '.join(p.args)})" for p in goal)
