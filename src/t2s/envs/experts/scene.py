"""Privileged simulator state for scripted experts: poses, extents, regions, goal predicates.

Everything here reads MuJoCo's state of a LIBERO env; nothing changes it. Extents come from
the *collision* geoms (boxes and meshes), which render profiles never touch, so an expert
acts identically whichever visual meshes are loaded.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from t2s import T2SError

GRIP_SITE = "gripper0_grip_site"
_MESH, _BOX = 7, 6  # mujoco.mjtGeom values


def _box_grid(half: np.ndarray, spacing: float | None) -> np.ndarray:
    """Corners of a box with half-sizes ``half``, or a grid through it at ``spacing``."""
    counts = [2] * 3 if spacing is None else [max(2, int(np.ceil(2 * h / spacing)) + 1) for h in half]
    axes = [np.linspace(-h, h, n) for h, n in zip(half, counts)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


@dataclass(frozen=True)
class Footprint:
    """An object's oriented horizontal box (world frame) and its vertical span.

    ``axis`` is the unit horizontal direction of the *narrow* side, ``width`` the extent
    along it and ``length`` the extent across it; ``center`` is the box centre in xy.
    """

    center: np.ndarray  # (2,)
    axis: np.ndarray  # (2,) unit, narrow direction
    width: float
    length: float
    bottom: float
    top: float

    @property
    def height(self) -> float:
        return self.top - self.bottom


@dataclass(frozen=True)
class Predicate:
    """One BDDL goal predicate, e.g. ``Predicate("on", ("akita_black_bowl_1", "plate_1"))``."""

    name: str
    args: tuple[str, ...]


class Scene:
    """Read-only view of a LIBERO env's objects, fixtures, region sites and gripper."""

    def __init__(self, env):
        self.env = env
        self.raw = env.raw

    @property
    def sim(self):
        return self.raw.sim

    # -- names ----------------------------------------------------------------------
    def is_site(self, name: str) -> bool:
        """Regions (``basket_1_contain_region``, ``flat_stove_1_cook_region``) are sites."""
        return name in self.raw.object_sites_dict

    def is_fixture(self, name: str) -> bool:
        return name in self.raw.fixtures_dict

    def site_parent(self, name: str) -> str | None:
        return self.raw.object_sites_dict[name].parent_name

    def movable_objects(self) -> list[str]:
        return list(self.raw.objects_dict)

    def _check_body(self, name: str) -> int:
        if name not in self.raw.obj_body_id:
            raise T2SError(
                f"{self.env.task.suite} task {self.env.task.task_id} has no object {name!r}; "
                f"it has {', '.join(sorted(self.raw.obj_body_id))}"
            )
        return self.raw.obj_body_id[name]

    # -- poses ----------------------------------------------------------------------
    def body_pos(self, name: str) -> np.ndarray:
        return self.sim.data.body_xpos[self._check_body(name)].copy()

    def body_quat(self, name: str) -> np.ndarray:
        """MuJoCo order (w, x, y, z)."""
        return self.sim.data.body_xquat[self._check_body(name)].copy()

    def body_mat(self, name: str) -> np.ndarray:
        return self.sim.data.body_xmat[self._check_body(name)].reshape(3, 3).copy()

    def site_pos(self, name: str) -> np.ndarray:
        return self.sim.data.get_site_xpos(name).copy()

    def site_mat(self, name: str) -> np.ndarray:
        return self.sim.data.get_site_xmat(name).reshape(3, 3).copy()

    def site_size(self, name: str) -> np.ndarray:
        """Half-sizes of a region site as LIBERO's predicates use them."""
        return np.asarray(self.raw.object_sites_dict[name].size, dtype=float)

    def pos(self, name: str) -> np.ndarray:
        """Position of an object body or a region site, whichever ``name`` is."""
        return self.site_pos(name) if self.is_site(name) else self.body_pos(name)

    def grip_pos(self) -> np.ndarray:
        """The point between the fingertips the OSC controller servoes."""
        return self.site_pos(GRIP_SITE)

    def grip_mat(self) -> np.ndarray:
        return self.site_mat(GRIP_SITE)

    def finger_qpos(self) -> np.ndarray:
        """The two finger joints (opening = their difference, ~0.08 m fully open)."""
        robot = self.raw.robots[0]
        return self.sim.data.qpos[robot._ref_gripper_joint_pos_indexes].copy()

    def grip_opening(self) -> float:
        q = self.finger_qpos()
        return float(q[0] - q[1])

    # -- geometry -------------------------------------------------------------------
    def _descendants(self, root: int) -> np.ndarray:
        """Ids of body ``root`` and all bodies below it."""
        parents = self.sim.model.body_parentid
        members = {root}
        for b in range(self.sim.model.nbody):  # bodies are listed parents first
            if parents[b] in members:
                members.add(b)
        return np.array(sorted(members))

    @cached_property
    def _bodies_below(self) -> dict[int, np.ndarray]:
        """Body id -> ids of itself and all descendant bodies (fixed at build time)."""
        return {root: self._descendants(root) for root in self.raw.obj_body_id.values()}

    @cached_property
    def _gripper_geoms(self) -> np.ndarray:
        root = self.sim.model.body_name2id(self.raw.robots[0].gripper.root_body)
        return self._solid_geoms(self._descendants(root))

    def _solid_geoms(self, bodies: np.ndarray) -> np.ndarray:
        m = self.sim.model
        solid = (m.geom_contype != 0) | (m.geom_conaffinity != 0)
        return np.flatnonzero(np.isin(m.geom_bodyid, bodies) & solid)

    def _collision_geoms(self, name: str) -> np.ndarray:
        return self._solid_geoms(self._bodies_below[self._check_body(name)])

    def collision_points(self, name: str, spacing: float | None = None) -> np.ndarray:
        """World-frame point cloud of an object's collision geoms, (N, 3).

        Meshes give their vertices, boxes their corners, or with ``spacing`` a grid filling
        them (so a thin drawer wall between two corners still counts as occupied).
        """
        clouds = self._geom_points(self._collision_geoms(name), spacing)
        if not clouds:
            raise T2SError(f"object {name!r} has no collision geometry to measure")
        return np.concatenate(clouds)

    def gripper_points(self, spacing: float) -> np.ndarray:
        """World-frame grid through the gripper's collision geoms (palm and fingers), (N, 3).

        Meshes are filled as their bounding boxes: the palm's collision mesh has vertices
        only at its edges, and the cells between them are just as solid.
        """
        return np.concatenate(self._geom_points(self._gripper_geoms, spacing, fill_meshes=True))

    def _geom_points(self, geoms: np.ndarray, spacing: float | None,
                     fill_meshes: bool = False) -> list[np.ndarray]:
        m, d = self.sim.model, self.sim.data
        clouds = []
        for g in geoms:
            if m.geom_type[g] == _MESH:
                mid = m.geom_dataid[g]
                start, n = m.mesh_vertadr[mid], m.mesh_vertnum[mid]
                local = m.mesh_vert[start : start + n]
                if fill_meshes:
                    lo, hi = local.min(axis=0), local.max(axis=0)
                    local = (lo + hi) / 2 + _box_grid((hi - lo) / 2, spacing)
            else:  # boxes, and the bounding box of other primitives
                half = m.geom_size[g] if m.geom_type[g] == _BOX else np.full(3, m.geom_rbound[g])
                local = _box_grid(half, spacing)
            clouds.append(local @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g])
        return clouds

    def footprint(self, name: str, step_deg: float = 2.0) -> Footprint:
        """The narrowest horizontal direction of an object and its box, from its geoms."""
        pts = self.collision_points(name)
        xy = pts[:, :2]
        best = None
        for theta in np.deg2rad(np.arange(0.0, 180.0, step_deg)):
            u = np.array([np.cos(theta), np.sin(theta)])
            proj = xy @ u
            width = proj.max() - proj.min()
            if best is None or width < best[0]:
                best = (width, u, proj)
        assert best is not None  # the loop ran: step_deg < 180
        width, u, proj = best
        v = np.array([-u[1], u[0]])
        proj_v = xy @ v
        center = u * (proj.max() + proj.min()) / 2 + v * (proj_v.max() + proj_v.min()) / 2
        return Footprint(
            center=center,
            axis=u,
            width=float(width),
            length=float(proj_v.max() - proj_v.min()),
            bottom=float(pts[:, 2].min()),
            top=float(pts[:, 2].max()),
        )

    def surface_below(self, xy: np.ndarray, z_from: float, only: str | None = None) -> float | None:
        """Height of the first collision surface straight below ``(xy, z_from)``.

        Casting a ray finds where a dropped object really lands: the floor of a basket or
        bowl, a plate, a cabinet top. With ``only``, surfaces of other bodies (the robot,
        the held object) are passed through. None if nothing (of ``only``) is below.
        """
        import mujoco

        group = np.array([1, 0, 0, 0, 0, 0], dtype=np.uint8)  # LIBERO's collision geoms
        allowed = None if only is None else set(self._bodies_below[self._check_body(only)])
        geom = np.array([-1], dtype=np.int32)
        down = np.array([0.0, 0.0, -1.0])
        z = z_from
        for _ in range(20):  # each pass-through restarts just below the surface it hit
            start = np.array([xy[0], xy[1], z], dtype=np.float64)
            dist = mujoco.mj_ray(self.sim.model._model, self.sim.data._data, start, down,
                                 group, 1, -1, geom)
            if dist < 0:
                return None
            z -= dist
            if allowed is None or self.sim.model.geom_bodyid[geom[0]] in allowed:
                return float(z)
            z -= 1e-4
        return None

    # -- task -----------------------------------------------------------------------
    def goal(self) -> list[Predicate]:
        """The task's BDDL goal as predicates (LIBERO parses them into ``parsed_problem``)."""
        return [
            Predicate(str(p[0]).lower(), tuple(str(a) for a in p[1:]))
            for p in self.raw.parsed_problem["goal_state"]
        ]

    def contacts(self, a: str, b: str) -> bool:
        """Whether two objects touch (LIBERO's own contact test)."""
        return bool(self.raw.check_contact(self.raw.get_object(a), self.raw.get_object(b)))

    def gripper_touches(self, name: str) -> bool:
        """Whether any finger geom touches the object (a held object touches both)."""
        robot = self.raw.robots[0]
        return bool(self.raw.check_contact(robot.gripper, self.raw.get_object(name)))
