"""Ray casting with embreex (Embree 4, triangle meshes only), and a plain numpy reference caster.

Facts this module is built around (DESIGN.md, "What is known about the engines"): a BVH build costs far
more than a cast, so nothing is rebuilt per frame. The static background is one committed scene in a
sensor-local frame (local = world − sensor origin, computed in float64, then float32, so coordinates of
10^5–10^6 m keep millimetres). Each vehicle template is one committed scene in its own vehicle frame; a
caller moves rays into it (o' = S⁻¹Rᵀ(o − c), d' = S⁻¹Rᵀd: the hit parameter t is unchanged). `run()`
casts one ray at a time on one thread but releases the GIL, so chunks of a batch run on a thread pool.
`dists=` is Embree's tfar per ray: only hits nearer than it are reported (it is written into: we pass
copies). A ray that misses keeps its tfar and reports geomID −1.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import trimesh
from embreex import rtcore_scene as rtcs
from embreex.mesh_construction import TriangleMesh

from sim.world.types import StaticScene

_MIN_CHUNK_RAYS = 4096  # below this a batch is cast on the calling thread


@dataclass(frozen=True)
class Hits:
    """Results of a batch of n rays.

    t_m    : (n,) float32, distance along the (unit) ray to the hit, metres; inf where nothing was hit
    prim   : (n,) int32, index of the triangle hit, −1 where nothing was hit
    normal : (n, 3) float32, Embree's geometric normal of the triangle hit (not normalised), mesh frame
    """

    t_m: np.ndarray
    prim: np.ndarray
    normal: np.ndarray


def _embree_scene(vertices: np.ndarray, faces: np.ndarray) -> rtcs.EmbreeScene | None:
    """A committed embreex scene of one triangle mesh; None when there are no triangles."""
    if len(faces) == 0:
        return None
    scene = rtcs.EmbreeScene()
    TriangleMesh(scene, np.ascontiguousarray(vertices, dtype=np.float32),
                 np.ascontiguousarray(faces, dtype=np.int32))
    # commit now (the first run() commits; geometry added later would be ignored until is_committed = 0)
    scene.run(np.zeros((1, 3), np.float32), np.array([[0.0, 0.0, 1.0]], np.float32), output=1)
    return scene


class ParallelCaster:
    """Casts batches on `threads` threads, the calling one and a pool of threads − 1 (embreex releases the
    GIL), in ≥ 8 chunks for load balance; the pool also runs other GIL-free work beside a cast (`share`)."""

    def __init__(self, threads: int = 1):
        self.threads = max(int(threads), 1)
        self._pool = ThreadPoolExecutor(self.threads - 1) if self.threads > 1 else None

    def share(self, tasks: Sequence[Callable[[], Any]]) -> SharedTasks:
        """Start `tasks` on the pool's threads; SharedTasks.finish() runs what no pool thread has taken yet
        on the calling thread and waits for the rest (so a busy pool holds nothing up)."""
        return SharedTasks(self._pool, tasks, min(self.threads - 1, len(tasks)))

    def run(self, scene: rtcs.EmbreeScene | None, origins: np.ndarray, dirs: np.ndarray,
            tfar_m: np.ndarray | float) -> Hits:
        """Cast n rays; origins, dirs : (n, 3) float32 (dirs unit length); tfar_m : (n,) or scalar, metres."""
        return self.run_segments([scene], np.array([0, len(origins)]), origins, dirs, tfar_m)

    def run_segments(self, scenes: Sequence[rtcs.EmbreeScene | None], bounds: np.ndarray, origins: np.ndarray,
                     dirs: np.ndarray, tfar_m: np.ndarray | float) -> Hits:
        """Cast rays bounds[i]:bounds[i + 1] on scenes[i] (None: nothing to hit), one Hits for all n rays.
        origins, dirs : (n, 3) float32; tfar_m : (n,) or scalar, metres. The work is cut into chunks of
        similar size over all segments (≥ 8 for a full frame on 2 threads), each written in place."""
        n = len(origins)
        origins = np.ascontiguousarray(origins, dtype=np.float32)
        dirs = np.ascontiguousarray(dirs, dtype=np.float32)
        tfar = np.empty(n, np.float32)
        tfar[:] = tfar_m  # our own copy: Embree writes into it
        hits = Hits(np.full(n, np.inf, np.float32), np.full(n, -1, np.int32), np.zeros((n, 3), np.float32))
        bounds = np.asarray(bounds, dtype=np.int64)
        pieces = [(sc, int(bounds[i]), int(bounds[i + 1])) for i, sc in enumerate(scenes)
                  if sc is not None and bounds[i + 1] > bounds[i]]
        total = sum(z - a for _, a, z in pieces)
        n_chunks = 1 if self._pool is None else int(np.clip(total // _MIN_CHUNK_RAYS, 1, max(8, 4 * self.threads)))
        tasks = _chunks(pieces, -(-total // n_chunks) if total else 1)

        def cast(task: list[tuple[rtcs.EmbreeScene, int, int]]) -> None:
            for scene, a, z in task:
                r = scene.run(origins[a:z], dirs[a:z], dists=tfar[a:z], output=1)
                hit = r["geomID"] >= 0
                hits.t_m[a:z][hit] = r["tfar"][hit]
                hits.prim[a:z][hit] = r["primID"][hit]
                hits.normal[a:z] = r["Ng"]

        self.share([functools.partial(cast, task) for task in tasks]).finish()
        return hits

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None


class SharedTasks:
    """Tasks taken in turn by pool threads and, at finish(), the calling thread: each runs once, on whichever
    thread takes it first (a list iterator's next is atomic under the GIL)."""

    def __init__(self, pool: ThreadPoolExecutor | None, tasks: Sequence[Callable[[], Any]], helpers: int):
        self._queue = iter(list(tasks))
        self._helpers = [pool.submit(self._drain) for _ in range(helpers)] if pool is not None else []

    def _drain(self) -> None:
        for task in self._queue:
            task()

    def finish(self) -> None:
        self._drain()
        for helper in self._helpers:
            helper.result()


def _chunks(pieces: list[tuple[Any, int, int]], step: int) -> list[list[tuple[Any, int, int]]]:
    """Cut (scene, start, stop) pieces into chunks of `step` rays (the last one shorter), a chunk running
    across piece boundaries, so that every chunk is about equally long."""
    chunks: list[list[tuple[Any, int, int]]] = [[]]
    room = step
    for scene, a, z in pieces:
        while a < z:
            if room == 0:
                chunks.append([])
                room = step
            b = min(z, a + room)
            chunks[-1].append((scene, a, b))
            room -= b - a
            a = b
    return [c for c in chunks if c]


class SceneCaster:
    """The static background (road, terrain, clutter) as one committed Embree scene, sensor-local frame.

    scene        : StaticScene in world coordinates
    origin_world : (3,) float64, the origin of the local frame (the sensor), world frame, metres
    Rays are given in the local frame (world axes, origin at `origin_world`).
    """

    def __init__(self, scene: StaticScene, origin_world: np.ndarray):
        self.origin_world = np.asarray(origin_world, dtype=np.float64).reshape(3)
        vertices_local = np.asarray(scene.vertices_world, dtype=np.float64) - self.origin_world  # float64 first
        self.face_label = np.asarray(scene.face_label, dtype=np.uint8)
        self._scene = _embree_scene(vertices_local.astype(np.float32), scene.faces)

    def cast(self, caster: ParallelCaster, origins_local: np.ndarray, dirs_local: np.ndarray,
             tfar_m: np.ndarray | float = np.inf) -> Hits:
        return caster.run(self._scene, origins_local, dirs_local, tfar_m)


class VehicleCaster:
    """One committed Embree scene per vehicle template, each in its vehicle frame (x fwd, y left, z up).

    templates : {template key → trimesh.Trimesh in the vehicle frame} (sim/world/vehicles.py `vehicle_templates()`)
    `centre[key]`, `radius_m[key]`: a bounding sphere of each template (bounding-box centre, half diagonal).
    """

    def __init__(self, templates: dict[str, trimesh.Trimesh]):
        self.templates = templates
        self._scenes = {k: _embree_scene(np.asarray(m.vertices), np.asarray(m.faces)) for k, m in templates.items()}
        self.box_lo = {k: np.asarray(m.bounds[0], dtype=np.float64) for k, m in templates.items()}
        self.box_hi = {k: np.asarray(m.bounds[1], dtype=np.float64) for k, m in templates.items()}

    def cast(self, caster: ParallelCaster, key: str, origins_tpl: np.ndarray, dirs_tpl: np.ndarray,
             tfar_m: np.ndarray | float) -> Hits:
        """Rays in template `key`'s frame (dirs need not be unit: t is the caller's ray parameter)."""
        return caster.run(self._scenes[key], origins_tpl, dirs_tpl, tfar_m)

    def cast_segments(self, caster: ParallelCaster, keys: Sequence[str], bounds: np.ndarray, origins_tpl: np.ndarray,
                      dirs_tpl: np.ndarray, tfar_m: np.ndarray) -> Hits:
        """Rays bounds[i]:bounds[i + 1] in template keys[i]'s frame, cast together on the caster's threads."""
        return caster.run_segments([self._scenes[k] for k in keys], bounds, origins_tpl, dirs_tpl, tfar_m)


def reference_cast(triangles: np.ndarray, origins: np.ndarray, dirs: np.ndarray,
                   chunk_rays: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """Brute-force Möller–Trumbore in float64: the nearest hit of every ray against every triangle.

    triangles : (F, 3, 3) float, vertices of each triangle
    origins, dirs : (n, 3) float
    Returns t (n,) float64 (inf on a miss) and the index of the triangle hit (n,) int64 (−1 on a miss).
    For small scenes only (n × F work); the test of the fast path.
    """
    tri = np.asarray(triangles, dtype=np.float64)
    o_all = np.asarray(origins, dtype=np.float64)
    d_all = np.asarray(dirs, dtype=np.float64)
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    t_out = np.full(len(o_all), np.inf)
    i_out = np.full(len(o_all), -1, dtype=np.int64)
    for a in range(0, len(o_all), chunk_rays):
        o, d = o_all[a:a + chunk_rays, None, :], d_all[a:a + chunk_rays, None, :]
        p = np.cross(d, e2[None])
        det = np.sum(e1[None] * p, axis=2)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            s = o - v0[None]
            u = np.sum(s * p, axis=2) * inv
            q = np.cross(s, e1[None])
            v = np.sum(d * q, axis=2) * inv
            t = np.sum(e2[None] * q, axis=2) * inv
            # a ray parallel to a triangle (det 0) has u, v of opposite infinities: u + v is nan there
            ok = (np.abs(det) > 1e-12) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        t = np.where(ok, t, np.inf)
        j = np.argmin(t, axis=1)
        t_min = t[np.arange(len(t)), j]
        t_out[a:a + chunk_rays] = t_min
        i_out[a:a + chunk_rays] = np.where(np.isfinite(t_min), j, -1)
    return t_out, i_out
