"""Render profiles: `upstream` (LIBERO's visuals as shipped) and `fast` (for CPU machines).

On a software renderer (llvmpipe) LIBERO's frames are geometry-bound: a scene has
250k-380k visual mesh faces. The `fast` profile

- decimates every large mesh that only visual geoms use (collision geoms never change)
  to a tenth of its faces, except the gripper the eye-in-hand camera looks at; textured
  meshes keep their texture seams, so every texel lands where it did;
- turns shadows, reflections and multisampling off (with decimated meshes, 4x MSAA and
  the reflective stove's mirrored re-render dominate a llvmpipe frame; see
  benchmarks/results/render.md).

Why the model is edited in place instead of recompiled from a modified XML: a new
compile would recompute body inertias from the (decimated) visual geoms and re-run
MuJoCo's constant setup, so physics could drift in the last bits, and robosuite/LIBERO
hold ids and references into the built sim. Editing in place only rewrites the face
lists of visual-only meshes (``mesh_face``/``mesh_facenormal``/``mesh_facetexcoord``,
``mesh_facenum``) and the normals those faces point at; vertices, inertias, collision
data and every other physics array stay untouched, so stepping is bit-identical. The
decimated faces only index original vertices (each simplified vertex is one its cluster
collapsed into), so code that reads ``mesh_vert`` (e.g. object extents) sees the same data.

Decimated face lists are computed once and cached under ``$T2S_CACHE_DIR/meshes``
(default ``~/.cache/t2s/meshes``), keyed by a hash of the compiled mesh data (which is
the asset's content after MuJoCo's scaling) and the decimation parameters.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from t2s import T2SError
from t2s.envs.gl import make_current
from t2s.files import cache_root, save_npz

RENDER_PROFILES = ("upstream", "fast")
MESH_GEOM = 7  # mujoco.mjtGeom.mjGEOM_MESH (mujoco is imported late, after GL set-up)


@dataclass(frozen=True)
class Decimation:
    """How the `fast` profile simplifies visual meshes; part of every cache key."""

    #: meshes with more faces than this are simplified ...
    min_faces: int = 300
    #: ... textured ones only above this: big triangles smear a texture's detail ...
    min_textured_faces: int = 1000
    #: ... to this fraction of their faces (but not below those floors)
    keep: float = 0.1
    #: bump when the algorithm changes, so stale cache entries are never read
    version: int = 4

    def floor(self, textured: bool) -> int:
        return self.min_textured_faces if textured else self.min_faces


FAST = Decimation()


def check_render_profile(profile: str) -> str:
    if profile not in RENDER_PROFILES:
        raise T2SError(f"unknown render profile {profile!r}; choose one of: {', '.join(RENDER_PROFILES)}")
    return profile


def mesh_cache_dir() -> Path:
    """Where decimated meshes live: ``$T2S_CACHE_DIR/meshes`` or ``~/.cache/t2s/meshes``."""
    return cache_root() / "meshes"


# -- which meshes ---------------------------------------------------------------------
def _is_visual_geom(model, geom: int) -> bool:
    return model.geom_contype[geom] == 0 and model.geom_conaffinity[geom] == 0


def visual_only_meshes(model) -> list[int]:
    """Meshes used by at least one geom and only by geoms that never collide."""
    users: dict[int, list[int]] = {}
    for geom in np.flatnonzero(model.geom_type == MESH_GEOM):
        users.setdefault(int(model.geom_dataid[geom]), []).append(int(geom))
    return sorted(m for m, geoms in users.items() if all(_is_visual_geom(model, g) for g in geoms))


def _subtree(model, root: int) -> set[int]:
    bodies = {root}
    for body in range(root + 1, model.nbody):  # MuJoCo numbers parents before children
        if int(model.body_parentid[body]) in bodies:
            bodies.add(body)
    return bodies


def _camera_carried_meshes(model) -> set[int]:
    """Meshes that move with an innermost body-mounted camera (eye-in-hand: the gripper).

    They fill that camera's frame from centimetres away, where decimation shows, so they
    keep every face. "Innermost": a camera on the robot's base would claim the whole arm.
    """
    mounts = {int(b) for b in model.cam_bodyid if b != 0}
    subtrees = {b: _subtree(model, b) for b in mounts}
    carried = set().union(*(t for b, t in subtrees.items() if not (mounts - {b}) & t), set())
    geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] in carried]
    return {int(model.geom_dataid[g]) for g in geoms if model.geom_type[g] == MESH_GEOM}


def shows_texture(model, mesh: int) -> bool:
    """Whether some geom draws this mesh with a textured material (else UVs don't matter)."""
    geoms = np.flatnonzero((model.geom_dataid == mesh) & (model.geom_type == MESH_GEOM) & (model.geom_matid >= 0))
    return bool(np.any(model.mat_texid[model.geom_matid[geoms]] >= 0))


def visual_face_count(model) -> int:
    """Faces the renderer draws for visual-only meshes (what the `fast` profile reduces)."""
    return int(sum(model.mesh_facenum[m] for m in visual_only_meshes(model)))


# -- one mesh -------------------------------------------------------------------------
@dataclass
class MeshData:
    """One compiled mesh, indices relative to its own vertex/normal/texcoord blocks."""

    vert: np.ndarray  # (V, 3) float32
    face: np.ndarray  # (F, 3) int32
    texcoord: np.ndarray | None  # (T, 2) float32, None unless a texture is drawn with it
    facetexcoord: np.ndarray  # (F, 3) int32
    normal: np.ndarray  # (3 F, 3) float32, the normal of each corner
    normal_capacity: int  # how many normals the model has room for

    @classmethod
    def read(cls, model, mesh: int) -> MeshData:
        va, vn = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
        fa, fn = model.mesh_faceadr[mesh], model.mesh_facenum[mesh]
        ta, tn = model.mesh_texcoordadr[mesh], model.mesh_texcoordnum[mesh]
        na, nn = model.mesh_normaladr[mesh], model.mesh_normalnum[mesh]
        normal = model.mesh_normal[na : na + nn][model.mesh_facenormal[fa : fa + fn].ravel()]
        return cls(
            vert=model.mesh_vert[va : va + vn].copy(),
            face=model.mesh_face[fa : fa + fn].copy(),
            texcoord=model.mesh_texcoord[ta : ta + tn].copy() if ta >= 0 and shows_texture(model, mesh) else None,
            facetexcoord=model.mesh_facetexcoord[fa : fa + fn].copy(),
            normal=normal.astype(np.float32),
            normal_capacity=int(nn),
        )

    def digest(self, params: Decimation) -> str:
        h = hashlib.sha256(json.dumps(asdict(params), sort_keys=True).encode())
        for array in (self.vert, self.face, self.facetexcoord, self.texcoord, self.normal):
            h.update(b"-" if array is None else np.ascontiguousarray(array).tobytes())
        return h.hexdigest()


@dataclass
class Simplified:
    """A decimated face list that indexes the original mesh's vertices and texcoords."""

    face: np.ndarray  # (F', 3) int32, original vertex indices
    facetexcoord: np.ndarray  # (F', 3) int32, original texcoord indices
    normal: np.ndarray  # (3 F', 3) float32, one normal per corner

    def save(self, path: Path) -> None:
        """Atomic: concurrent builders never see (or leave) a half-written file."""
        save_npz(path, face=self.face, facetexcoord=self.facetexcoord, normal=self.normal)

    @classmethod
    def load(cls, path: Path) -> Simplified | None:
        try:
            with np.load(path) as z:
                return cls(z["face"], z["facetexcoord"], z["normal"])
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile):
            return None  # missing or unreadable: rebuild it

    def fits(self, mesh: MeshData) -> bool:
        """Whether it can belong to `mesh` (a damaged entry must never reach the model)."""
        return (
            self.face.ndim == 2 and self.face.shape[1] == 3 and self.facetexcoord.shape == self.face.shape
            and self.normal.shape == (3 * len(self.face), 3)
            and self.face.min() >= 0 and self.face.max() < len(mesh.vert)
        )


def _drop_degenerate(face: np.ndarray) -> np.ndarray:
    ok = (face[:, 0] != face[:, 1]) & (face[:, 1] != face[:, 2]) & (face[:, 0] != face[:, 2])
    return face[ok]


def _face_normals(points: np.ndarray, face: np.ndarray) -> np.ndarray:
    p = points[face]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _best_corners(welded: np.ndarray, normal: np.ndarray, new_face: np.ndarray,
                  face_normal: np.ndarray, max_candidates: int = 8) -> np.ndarray:
    """For each new corner, the original corner at its vertex whose normal fits the face.

    A welded vertex has several original corners (one per face around it, and more than
    one normal at creases); the one whose normal is closest to the simplified face's
    normal keeps upstream's smooth shading and hard edges.
    """
    order = np.argsort(welded, kind="stable")
    count = np.bincount(welded)
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    k = int(min(count.max(), max_candidates))
    slot = np.minimum(np.arange(k)[None, :], count[:, None] - 1)
    candidates = order[start[:, None] + slot]  # (W, k) original corner ids
    cand = candidates[new_face]  # (F', 3, k)
    score = np.einsum("fckd,fd->fck", normal[cand], face_normal)
    best = np.argmax(score, axis=2)
    return np.take_along_axis(cand, best[..., None], axis=2)[..., 0]


def _survivors(mapping: np.ndarray, collapses: np.ndarray, n: int) -> np.ndarray:
    """For each simplified vertex, the original vertex all its cluster collapsed into.

    Using it (instead of the simplifier's optimised position) keeps the vertex on the
    original surface and, where several vertices share a position (texture seams),
    on the right side of the seam.
    """
    survivor = np.ones(n, dtype=bool)
    survivor[np.asarray(collapses, dtype=np.int64).reshape(-1, 2)[:, 1]] = False
    rep = np.full(int(mapping.max()) + 1, -1, dtype=np.int64)
    rep[mapping[survivor]] = np.flatnonzero(survivor)
    return rep


def simplify_mesh(mesh: MeshData, params: Decimation) -> Simplified:
    """Decimate a (triangle-soup) compiled mesh, reusing its vertices and texcoords.

    Corners are welded by position and texcoord so that the simplifier sees connected
    surface patches; texture seams are kept as borders that never collapse, so every
    simplified corner keeps an exact texcoord of the original. Each simplified vertex is
    the original vertex its cluster collapsed into, so the faces only index data the
    model already has; each corner takes the normal of the best-fitting original corner.
    """
    import fast_simplification

    corner_vert, corner_tex = mesh.face.ravel(), mesh.facetexcoord.ravel()
    key = mesh.vert[corner_vert]
    textured = mesh.texcoord is not None
    if mesh.texcoord is not None:
        key = np.concatenate([key, mesh.texcoord[corner_tex]], axis=1)
    uniq, welded = np.unique(key, axis=0, return_inverse=True)
    welded = welded.ravel()
    points = uniq[:, :3].astype(np.float64)
    topo = _drop_degenerate(welded.reshape(-1, 3))
    target = min(max(params.floor(textured), int(params.keep * len(mesh.face))), len(topo) - 1)
    _, _, collapses = fast_simplification.simplify(
        points, topo, target_count=target, preserve_border=textured, return_collapses=True
    )
    _, new_topo, mapping = fast_simplification.replay_simplification(points, topo, collapses)
    new_face = _survivors(mapping, collapses, len(points))[new_topo]
    new_face = _drop_degenerate(new_face[(new_face >= 0).all(axis=1)])
    face_normal = _face_normals(points, new_face)
    corner = _best_corners(welded, mesh.normal, new_face, face_normal)
    normal = mesh.normal[corner]  # (F', 3, 3)
    # a face folded over by the simplifier (or snapped across a thin wall) would be lit
    # from behind; turn such normals to the face's side
    backwards = np.einsum("fcd,fd->fc", normal, face_normal) < 0
    normal = np.where(backwards[..., None], -normal, normal)
    return Simplified(
        face=corner_vert[corner].astype(np.int32),
        facetexcoord=corner_tex[corner].astype(np.int32),
        normal=normal.reshape(-1, 3).astype(np.float32),
    )


def cached_simplify(mesh: MeshData, params: Decimation, cache: Path) -> Simplified:
    """`simplify_mesh` through the on-disk cache."""
    path = cache / f"{mesh.digest(params)}.npz"
    found = Simplified.load(path) if path.exists() else None
    if found is None or not found.fits(mesh):
        found = simplify_mesh(mesh, params)
        found.save(path)
    return found


def _write(model, mesh: int, s: Simplified) -> None:
    """Point the mesh at the simplified faces (the face/normal blocks only shrink)."""
    fa, na, n = model.mesh_faceadr[mesh], model.mesh_normaladr[mesh], len(s.face)
    model.mesh_face[fa : fa + n] = s.face
    model.mesh_facetexcoord[fa : fa + n] = s.facetexcoord
    model.mesh_facenormal[fa : fa + n] = np.arange(3 * n, dtype=np.int32).reshape(n, 3)
    model.mesh_normal[na : na + 3 * n] = s.normal
    model.mesh_facenum[mesh] = n


def decimate_visual_meshes(model, params: Decimation = FAST, cache: Path | None = None) -> list[int]:
    """Simplify every large visual-only mesh of a compiled model in place; returns them."""
    cache = cache or mesh_cache_dir()
    changed = []
    keep_all = _camera_carried_meshes(model)
    for mesh in visual_only_meshes(model):
        if mesh in keep_all or model.mesh_facenum[mesh] <= params.min_faces:
            continue
        data = MeshData.read(model, mesh)
        if len(data.face) <= params.floor(data.texcoord is not None):
            continue
        s = cached_simplify(data, params, cache)
        if 3 * len(s.face) > data.normal_capacity or len(s.face) >= len(data.face):
            continue  # no room for one normal per corner, or nothing gained
        _write(model, mesh, s)
        changed.append(mesh)
    return changed


# -- the profile ----------------------------------------------------------------------
#: Scene flags the `fast` profile turns off: shadows, and reflections (each visible
#: reflective box, e.g. LIBERO's stove, re-renders the whole scene mirrored).
FAST_SCENE_FLAGS_OFF = ("mjRND_SHADOW", "mjRND_REFLECTION")
#: Multisampling of the offscreen buffer in the `fast` profile. Upstream's 4x MSAA costs
#: half of a decimated frame on llvmpipe; without it edges alias slightly.
FAST_OFFSCREEN_SAMPLES = 0


def _configure_renderer(raw_env) -> None:
    """Rebuild a live render context from the edited model, with the fast scene flags."""
    import mujoco

    ctx = getattr(raw_env.sim, "_render_context_offscreen", None)
    if ctx is None:
        return  # no cameras: a context created later reads the edited model
    make_current(raw_env.sim)
    ctx.con.free()  # what robosuite itself does to resize: re-uploads meshes and textures
    ctx._set_mujoco_context_and_buffers()
    for flag in FAST_SCENE_FLAGS_OFF:
        ctx.scn.flags[getattr(mujoco.mjtRndFlag, flag)] = 0


def apply_render_profile(raw_env, profile: str) -> None:
    """Change a freshly built robosuite env's visuals in place; physics never changes."""
    check_render_profile(profile)
    applied = getattr(raw_env, "_t2s_render_profile", "upstream")
    if applied == profile:
        return
    if applied != "upstream":
        raise T2SError(f"this env already uses render profile {applied!r}; build a new env for {profile!r}")
    if profile == "fast":
        model = raw_env.sim.model._model
        decimate_visual_meshes(model)
        model.light_castshadow[:] = 0
        model.vis.quality.offsamples = FAST_OFFSCREEN_SAMPLES
        _configure_renderer(raw_env)
    raw_env._t2s_render_profile = profile


def check_same_render_profile(dataset_profile: str, eval_profile: str) -> None:
    """Refuse to evaluate (or train) with visuals other than those of the demonstrations."""
    if dataset_profile != eval_profile:
        raise T2SError(
            f"the demonstrations were rendered with render profile {dataset_profile!r} but "
            f"evaluation uses {eval_profile!r}; a policy must see the same visuals in both. "
            f"Evaluate with --render-profile {dataset_profile}, or generate demos with "
            f"--render-profile {eval_profile}"
        )
