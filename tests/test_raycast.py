"""The Embree casters against the brute-force numpy reference, on small real scenes."""

from __future__ import annotations

import itertools

import numpy as np
import trimesh

from sim.frames import R_world_vehicle
from sim.sensor.raycast import ParallelCaster, SceneCaster, VehicleCaster, reference_cast
from sim.world.types import LABEL_CLUTTER, LABEL_ROAD, StaticScene


def _scene(offset: np.ndarray) -> StaticScene:
    """A 200 m road square, two boxes and a tilted panel, shifted by `offset` (world metres)."""
    parts = [trimesh.Trimesh([[-100, -100, 0], [100, -100, 0], [100, 100, 0], [-100, 100, 0]],
                             [[0, 1, 2], [0, 2, 3]], process=False)]
    for centre, ext in (((12.0, 3.0, 1.0), (2.0, 2.0, 2.0)), ((-8.0, -6.0, 2.5), (1.0, 4.0, 5.0))):
        box = trimesh.creation.box(extents=ext)
        box.apply_translation(centre)
        parts.append(box)
    panel = trimesh.Trimesh([[5, -10, 0.5], [9, -12, 0.5], [7, -11, 4.0]], [[0, 1, 2]], process=False)
    parts.append(panel)
    mesh = trimesh.util.concatenate(parts)
    label = np.full(len(mesh.faces), LABEL_CLUTTER, np.uint8)
    label[:2] = LABEL_ROAD
    return StaticScene(mesh.vertices + offset, mesh.faces.astype(np.int64), label)


def _rays(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d[:, 2] = -np.abs(d[:, 2]) * 0.5  # mostly downward: most rays hit something
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_scene_caster_matches_reference_and_threads_agree():
    scene = _scene(np.zeros(3))
    sensor = np.array([0.5, -0.5, 3.0])
    dirs = _rays(3000, 1)
    caster = SceneCaster(scene, sensor)
    one, two = ParallelCaster(1), ParallelCaster(2)
    tfar = np.full(len(dirs), 500.0, np.float32)
    tfar_before = tfar.copy()
    fast1 = caster.cast(one, np.zeros((len(dirs), 3), np.float32), dirs.astype(np.float32), tfar)
    fast2 = caster.cast(two, np.zeros((len(dirs), 3), np.float32), dirs.astype(np.float32), tfar)
    np.testing.assert_array_equal(tfar, tfar_before)  # the caller's tfar is not written into
    tri = scene.vertices_world[scene.faces] - sensor
    t_ref, i_ref = reference_cast(tri, np.zeros_like(dirs), dirs)
    hit = np.isfinite(t_ref)
    assert hit.mean() > 0.9
    np.testing.assert_array_equal(np.isfinite(fast1.t_m), hit)
    np.testing.assert_allclose(fast1.t_m[hit], t_ref[hit], atol=1e-3)
    assert np.mean(fast1.prim[hit] == i_ref[hit]) > 0.999  # shared edges may go either way
    np.testing.assert_array_equal(fast1.t_m, fast2.t_m)
    np.testing.assert_array_equal(fast1.prim, fast2.prim)
    one.close()
    two.close()


def test_tfar_limits_hits():
    scene = _scene(np.zeros(3))
    dirs = _rays(500, 2).astype(np.float32)
    caster, pc = SceneCaster(scene, np.array([0.0, 0.0, 3.0])), ParallelCaster(1)
    full = caster.cast(pc, np.zeros_like(dirs), dirs, np.inf)
    cut = caster.cast(pc, np.zeros_like(dirs), dirs, 6.0)
    near = full.t_m < 6.0
    np.testing.assert_array_equal(cut.t_m[near], full.t_m[near])
    assert np.all(np.isinf(cut.t_m[~near])) and np.all(cut.prim[~near] == -1)


def test_large_offset_scene_keeps_millimetres():
    dirs = _rays(2000, 3).astype(np.float32)
    pc = ParallelCaster(1)
    sensor = np.array([0.5, -0.5, 3.0])
    near = SceneCaster(_scene(np.zeros(3)), sensor).cast(pc, np.zeros_like(dirs), dirs)
    big = np.array([5.0e5, 5.0e5, 120.0])
    far = SceneCaster(_scene(big), sensor + big).cast(pc, np.zeros_like(dirs), dirs)
    np.testing.assert_array_equal(np.isfinite(near.t_m), np.isfinite(far.t_m))
    ok = np.isfinite(near.t_m)
    assert np.max(np.abs(near.t_m[ok] - far.t_m[ok])) <= 1e-3
    # the naive way (float32 world coordinates) is what the local frame avoids
    assert np.float32(5.0e5 + 0.3) - np.float32(5.0e5) != np.float32(0.3)


def test_vehicle_caster_moves_rays_into_the_template_frame():
    box = trimesh.creation.box(extents=(4.0, 2.0, 1.5))
    box.apply_translation((0.0, 0.0, 0.75))
    vc, pc = VehicleCaster({"car": box}), ParallelCaster(1)
    # the vehicle: yaw 35 deg, slope 4 deg, scaled to 5.0 × 1.8 × 1.6, at c in the sensor-local frame
    R = R_world_vehicle(np.radians(35.0), np.radians(4.0))[0]
    scale = np.array([5.0 / 4.0, 1.8 / 2.0, 1.6 / 1.5])
    c = np.array([9.0, 4.0, -3.0])
    rng = np.random.default_rng(4)
    target = c + rng.uniform([-2, -1, 0], [2, 1, 1.5], size=(800, 3)) @ (R * scale).T  # inside the box
    dirs = target / np.linalg.norm(target, axis=1, keepdims=True)
    o_t = np.tile(-(R.T @ c) / scale, (len(dirs), 1))
    d_t = (dirs @ R) / scale
    fast = vc.cast(pc, "car", o_t.astype(np.float32), d_t.astype(np.float32), np.inf)
    placed = (box.vertices * scale) @ R.T + c
    t_ref, _ = reference_cast(placed[box.faces], np.zeros_like(dirs), dirs)
    assert np.all(np.isfinite(t_ref))
    np.testing.assert_allclose(fast.t_m, t_ref, atol=1e-3)


def test_segments_on_several_scenes_are_cast_alike_on_any_number_of_threads():
    """run_segments: rays bounds[i]:bounds[i + 1] on scene i (None: no hits), chunks running across the
    segment boundaries; each segment's hits equal a cast of it alone, on 1, 2 or 3 threads."""
    near, far = _scene(np.zeros(3)), _scene(np.array([0.0, 0.0, -20.0]))
    scenes = [SceneCaster(near, np.array([0.5, -0.5, 3.0])), None, SceneCaster(far, np.array([0.5, -0.5, 3.0]))]
    dirs = _rays(20000, 2).astype(np.float32)  # 5 chunks of ~4096 rays on 2 threads
    origins = np.zeros_like(dirs)
    bounds = np.array([0, 9000, 9500, 20000])
    embree = [s._scene if s is not None else None for s in scenes]
    alone = [ParallelCaster(1).run(embree[i], origins[a:z], dirs[a:z], 500.0) if embree[i] is not None else None
             for i, (a, z) in enumerate(itertools.pairwise(bounds))]
    assert np.isfinite(alone[0].t_m).mean() > 0.9 and np.isfinite(alone[2].t_m).mean() > 0.5
    for threads in (1, 2, 3):
        pc = ParallelCaster(threads)
        hits = pc.run_segments(embree, bounds, origins, dirs, 500.0)
        pc.close()
        for i, (a, z) in enumerate(itertools.pairwise(bounds)):
            if alone[i] is None:
                assert np.all(np.isinf(hits.t_m[a:z])) and np.all(hits.prim[a:z] == -1)
            else:
                np.testing.assert_array_equal(hits.t_m[a:z], alone[i].t_m)
                np.testing.assert_array_equal(hits.prim[a:z], alone[i].prim)
                np.testing.assert_array_equal(hits.normal[a:z], alone[i].normal)
