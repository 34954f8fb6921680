"""The LiDAR scan: analytic geometry, beam tables, the fast path against the reference, motion, labels,
sensor effects and determinism. Real embreex, real trimesh meshes; scenes built here."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from sim.config import SensorConfig
from sim.errors import ScenarioError
from sim.frames import R_from_rpy_deg, R_world_vehicle
from sim.sensor.catalogue import get_sensor, with_columns
from sim.sensor.lidar import INTENSITY_REF_RANGE_M, REFLECTIVITY, Lidar, VehicleTrack
from sim.sensor.raycast import reference_cast
from sim.world.types import LABEL_CLUTTER, LABEL_ROAD, LABEL_VEHICLE, StaticScene, VehicleStates
from sim.world.vehicles import place_vehicles, vehicle_templates
from sim.world.vtypes import VTYPES

NOISE_OFF = {"range_noise_m": 0.0, "angle_jitter_deg": 0.0, "dropout": 0.0}
EYE3, ZERO3 = np.eye(3), np.zeros(3)


def road_scene(R_world_road: np.ndarray = EYE3, offset: np.ndarray = ZERO3, half_m: float = 400.0,
               dome_m: float = 0.0) -> StaticScene:
    """A flat road square (two triangles) in the road frame's XY plane through `offset`; optionally a
    closed box of half-size dome_m around it (clutter) so that every ray hits something."""
    h = half_m
    verts = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    labels = [LABEL_ROAD, LABEL_ROAD]
    if dome_m:
        box = trimesh.creation.box(extents=(2 * dome_m,) * 3)
        faces = np.vstack([faces, box.faces + len(verts)])
        verts = np.vstack([verts, box.vertices])
        labels += [LABEL_CLUTTER] * len(box.faces)
    return StaticScene(verts @ R_world_road.T + offset, faces, np.array(labels, np.uint8))


def box_templates() -> dict[str, trimesh.Trimesh]:
    """One box per vehicle type, L × W × H, footprint centre at the origin, on z = 0."""
    out = {}
    for vid, vt in VTYPES.items():
        box = trimesh.creation.box(extents=(vt.length_m, vt.width_m, vt.height_m))
        box.apply_translation((0.0, 0.0, vt.height_m / 2))
        out[vid] = box
    return out


def states(t_s: float, rows: list[tuple[str, str, tuple, float, float]], offset=ZERO3) -> VehicleStates:
    """VehicleStates from rows (id, vtype, centre at t = 0, heading_deg, speed): constant velocity."""
    ids = np.array([r[0] for r in rows])
    vt = np.array([r[1] for r in rows])
    heading = np.radians([r[3] for r in rows])
    speed = np.array([r[4] for r in rows], dtype=float)
    c0 = np.array([r[2] for r in rows], dtype=float).reshape(-1, 3)
    fwd = np.stack([np.cos(heading), np.sin(heading), np.zeros_like(heading)], axis=1)
    dims = np.array([[VTYPES[v].length_m, VTYPES[v].width_m, VTYPES[v].height_m] for v in vt]).reshape(-1, 3)
    return VehicleStates(time_s=t_s, ids=ids, vtype=vt, vclass=vt, centre_world=c0 + fwd * speed[:, None] * t_s
                         + offset, heading_rad=heading, slope_rad=np.zeros(len(rows)), speed_mps=speed,
                         length_m=dims[:, 0], width_m=dims[:, 1], height_m=dims[:, 2])


def make_lidar(scene, model="ouster-os1-64", columns=512, templates=None, origin=(0.0, 0.0, 6.0),
               R_world_road=EYE3, seed=0, **cfg_kw) -> Lidar:
    spec = with_columns(get_sensor(model), columns)
    cfg = SensorConfig(model=model, columns=columns, **{**NOISE_OFF, **cfg_kw})
    return Lidar(spec, cfg, scene, box_templates() if templates is None else templates, np.asarray(origin, float),
                 R_world_road, np.random.default_rng(seed))


NO_CARS = states(0.0, [])


def test_level_sensor_sees_the_road_at_minus_h():
    h = 6.0
    lidar = make_lidar(road_scene(), origin=(3.0, -2.0, h))
    frame = lidar.scan(0.0, np.eye(3), NO_CARS, NO_CARS)
    assert np.all(frame.label == LABEL_ROAD)
    assert np.max(np.abs(frame.points_sensor[:, 2] + h)) <= 1e-3
    # exactly the downward beams whose road range is within the sensor's limits return, in every column
    el = np.radians(lidar.spec.elevation_deg)
    r_road = np.where(el < 0, h / np.sin(np.maximum(-el, 1e-9)), np.inf)
    expected = (r_road >= lidar.spec.min_range_m) & (r_road <= lidar.spec.max_range_m)
    assert len(frame) == expected.sum() * lidar.columns
    np.testing.assert_allclose(np.linalg.norm(frame.points_sensor, axis=1), r_road[frame.ring], atol=1e-3)


@pytest.mark.parametrize("rpy", [(4.0, 10.0, 6.0), (-3.0, 2.0, -20.0), (0.0, 0.0, 45.0), (8.0, -6.0, 85.0)])
def test_mis_mounted_points_lie_on_the_road_plane(rpy):
    # a road heading 30 deg east of north-east with a 5 % grade: the road frame is not the world's
    g, psi = np.arctan(0.05), np.radians(30.0)
    X = np.array([np.cos(psi) * np.cos(g), np.sin(psi) * np.cos(g), np.sin(g)])
    Y = np.array([-np.sin(psi), np.cos(psi), 0.0])
    R_world_road = np.column_stack([X, Y, np.cross(X, Y)])
    h = 5.5
    site = np.array([100.0, 50.0, 7.0])
    origin = site + R_world_road @ np.array([0.0, -4.0, h])
    lidar = make_lidar(road_scene(R_world_road, site), origin=origin, R_world_road=R_world_road)
    R_road_sensor = R_from_rpy_deg(*rpy)
    frame = lidar.scan(0.0, R_road_sensor, NO_CARS, NO_CARS)
    assert len(frame) > 5000
    p_road = frame.points_sensor.astype(np.float64) @ R_road_sensor.T
    assert np.max(np.abs(p_road[:, 2] + h)) <= 1e-3
    # the mis-mount is visible in the raw sensor frame (what a calibrator must undo)
    assert np.max(np.abs(frame.points_sensor[:, 2] + h)) > 0.1 or rpy[:2] == (0.0, 0.0)


def test_beam_angles_times_and_rings_match_the_table():
    spec = get_sensor("hesai-pandar64")
    lidar = make_lidar(road_scene(dome_m=60.0), model="hesai-pandar64", columns=900, origin=(0.0, 0.0, 2.0))
    frame = lidar.scan(5.0, np.eye(3), NO_CARS, NO_CARS)
    assert len(frame) == 900 * 64  # the dome catches every ray
    p = frame.points_sensor.astype(np.float64)
    r = np.linalg.norm(p, axis=1)
    el = np.degrees(np.arcsin(p[:, 2] / r))
    np.testing.assert_allclose(el, spec.elevation_deg[frame.ring], atol=0.01)
    col = np.rint(frame.time_s * 900 * lidar.cfg.rate_hz).astype(int)
    np.testing.assert_allclose(frame.time_s, col / (900 * 10.0), atol=1e-7)
    az = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
    az_expected = -360.0 * col / 900 + spec.azimuth_offset_deg[frame.ring]  # clockwise spin
    np.testing.assert_allclose((az - az_expected + 180.0) % 360.0 - 180.0, 0.0, atol=0.01)
    # firing order: column by column, rings ascending within a column
    key = col * 64 + frame.ring
    assert np.all(np.diff(key) > 0)
    assert frame.ring.dtype == np.int16 and frame.time_s.dtype == np.float32


def test_box_vehicle_is_hit_at_the_analytic_ranges():
    # a passenger box (5.0 × 1.8 × 1.5) parked 20 m ahead; the sensor 1 m up sees only its rear face x = 17.5
    h = 1.0
    lidar = make_lidar(road_scene(), model="ouster-os1-128", columns=2048, origin=(0.0, 0.0, h))
    cars = states(0.0, [("car", "passenger", (20.0, 0.0, 0.0), 0.0, 0.0)])
    frame = lidar.scan(0.0, np.eye(3), cars, cars)
    veh = frame.label == LABEL_VEHICLE
    assert veh.sum() > 100
    assert np.all(frame.instance[veh] == 0) and np.all(frame.instance[~veh] == -1)
    assert list(frame.vehicle_ids) == ["car"]
    p = frame.points_sensor[veh].astype(np.float64)
    np.testing.assert_allclose(p[:, 0], 17.5, atol=1e-3)
    # every ray whose line meets the face rectangle hits it, at r = 17.5 / d_x, and no other ray does
    d = lidar.dirs_sensor
    with np.errstate(divide="ignore"):
        r_face = np.where(d[:, 0] > 0, 17.5 / d[:, 0], np.inf)
    y, z = r_face * d[:, 1], r_face * d[:, 2] + h
    inside = (np.abs(y) < 0.9 - 1e-4) & (z > 1e-4) & (z < 1.5 - 1e-4)
    edge = (np.abs(np.abs(y) - 0.9) <= 1e-4) | (np.abs(z) <= 1e-4) | (np.abs(z - 1.5) <= 1e-4)
    ray = np.rint(frame.time_s[veh] * 2048 * 10.0).astype(int) * lidar.beams + frame.ring[veh]
    hit = np.zeros(len(d), dtype=bool)
    hit[ray] = True
    assert np.all(hit[inside]) and not np.any(hit & ~inside & ~edge)
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), r_face[ray], atol=1e-3)


MOVING = [  # id, vtype, centre at t = 0, heading deg, speed m/s
    ("p0", "passenger", (-12.0, 9.0, 0.0), 0.0, 30.0),
    ("t1", "truck", (25.0, 12.5, 0.0), 180.0, 25.0),
    ("b2", "bus", (-30.0, -14.0, 0.0), 20.0, 15.0),
    ("m3", "motorcycle", (8.0, -7.0, 0.0), -60.0, 30.0),
    ("p4", "passenger", (14.0, 2.0, 0.0), 135.0, 20.0),
    ("w5", "passenger", (17.7, -3.1, 0.0), 90.0, 10.0),  # across azimuth 0 of a sensor yawed by -10 deg
    ("b6", "bus", (-3.0, 5.5, 0.0), 0.0, 15.0),  # so near that the sensor is inside its bounding sphere
]


def test_fast_path_matches_the_reference_caster_with_moving_vehicles():
    templates = vehicle_templates()
    scene = road_scene(half_m=120.0)
    origin = np.array([0.0, 0.0, 4.0])
    R_road_sensor = R_from_rpy_deg(2.0, 6.0, -10.0)
    lidar = make_lidar(scene, model="velodyne-vlp16", columns=720, templates=templates, origin=origin,
                       motion_slice_s=0.0)
    s0, s1 = states(0.0, MOVING), states(0.1, MOVING)  # snapshots at 0 and 0.1 s, the scan from 0.02 s
    frame = lidar.scan(0.02, R_road_sensor, s0, s1)
    assert (frame.label == LABEL_VEHICLE).sum() > 200
    # the reference: per column, every vehicle placed at that column's firing time, brute-force casting
    track = VehicleTrack.between(s0, s1)
    dirs_world = lidar.dirs_sensor @ R_road_sensor.T
    static_tri = scene.vertices_world[scene.faces] - origin
    C, B = lidar.columns, lidar.beams
    t_ref = np.full(C * B, np.inf)
    is_veh = np.zeros(C * B, dtype=bool)
    for c in range(C):  # per column: a few hundred triangles × 16 rays
        mesh = place_vehicles(templates, track.states_at(0.02 + c / (C * 10.0)))
        tri = np.concatenate([static_tri, mesh.vertices[mesh.faces] - origin])
        t, i = reference_cast(tri, np.zeros((B, 3)), dirs_world[c * B:(c + 1) * B])
        t_ref[c * B:(c + 1) * B], is_veh[c * B:(c + 1) * B] = t, i >= len(static_tri)
    ok = (t_ref >= lidar.spec.min_range_m) & (t_ref <= lidar.spec.max_range_m)
    ray = np.rint(frame.time_s * C * 10.0).astype(int) * B + frame.ring
    np.testing.assert_array_equal(np.sort(ray), np.flatnonzero(ok))
    np.testing.assert_allclose(np.linalg.norm(frame.points_sensor, axis=1), t_ref[ray], atol=1e-3)
    np.testing.assert_array_equal(frame.label == LABEL_VEHICLE, is_veh[ray])


def test_motion_distortion_vehicle_is_where_it_was_at_each_firing():
    # a passenger car passing 20 m to the right at 30 m/s; the clockwise sweep crosses it in ~4 ms
    scene = road_scene()
    row = [("car", "passenger", (-1.0, -20.0, 0.0), 0.0, 30.0)]
    s0, s1 = states(0.0, row), states(0.1, row)
    # HDL-32E: no azimuth offsets, so all beams of a column see the same azimuth at the same time
    exact = make_lidar(scene, model="velodyne-hdl32e", columns=4340, origin=(0.0, 0.0, 1.2), motion_slice_s=0.0)
    default = make_lidar(scene, model="velodyne-hdl32e", columns=4340, origin=(0.0, 0.0, 1.2))
    assert default.cfg.motion_slice_s > 0
    for lidar, tol in ((exact, 1e-3), (default, 1e-2)):
        frame = lidar.scan(0.0, np.eye(3), s0, s1)
        veh = frame.label == LABEL_VEHICLE
        p, t = frame.points_sensor[veh].astype(np.float64), frame.time_s[veh].astype(np.float64)
        assert len(p) > 100
        x_centre = -1.0 + 30.0 * t  # the car's centre when each point's column fired
        np.testing.assert_allclose(p[:, 1], -20.0 + 0.9, atol=1e-3)  # its left side faces the sensor
        assert np.all(np.abs(p[:, 0] - x_centre) <= 2.5 + tol)
        # it is smeared: the sweep runs against the car's travel, so it looks shorter by v · (sweep time)
        # (12 cm here), while compensated for each firing time it spans its full length (up to sampling)
        sweep_s = t.max() - t.min()
        assert 30.0 * sweep_s > 0.1
        assert np.ptp(p[:, 0]) < 5.0 - 0.8 * 30.0 * sweep_s
        assert np.ptp(p[:, 0] - x_centre) > 5.0 - 0.15


def test_instance_points_lie_in_their_truth_boxes():
    templates = vehicle_templates()
    rows = [*MOVING, ("late", "passenger", (0.0, 18.0, 0.0), 90.0, 30.0)]
    s0 = states(0.0, MOVING[1:])  # "p0" leaves after t0, "late" appears at t1
    s1 = states(0.1, [r for r in rows if r[0] != "p0"])
    R_road_sensor = R_from_rpy_deg(4.0, 10.0, 6.0)
    origin = np.array([1.0, 1.0, 5.0])
    lidar = make_lidar(road_scene(), model="ouster-os1-64", columns=1024, templates=templates, origin=origin,
                       motion_slice_s=0.0)
    frame = lidar.scan(0.0, R_road_sensor, s0, s1)
    assert list(frame.vehicle_ids[:-1]) == list(s0.ids) and frame.vehicle_ids[-1] == "late"
    track = VehicleTrack.between(s0, s1)
    p_world = frame.points_sensor.astype(np.float64) @ R_road_sensor.T + origin
    seen = set()
    for v in range(len(track)):
        mine = frame.instance == v
        if not mine.any():
            continue
        seen.add(frame.vehicle_ids[v])
        c, h, s = track.poses(frame.time_s[mine].astype(np.float64) + 0.0)
        idx = np.arange(mine.sum())
        R = R_world_vehicle(h[idx, v], s[idx, v])
        p_veh = np.einsum("nji,nj->ni", R, p_world[mine] - c[idx, v])
        L, W, H = track.dims_m[v]
        tol = 1e-3
        assert np.all(np.abs(p_veh[:, 0]) <= L / 2 + tol) and np.all(np.abs(p_veh[:, 1]) <= W / 2 + tol)
        assert np.all(p_veh[:, 2] >= -tol) and np.all(p_veh[:, 2] <= H + tol)
    assert {"t1", "b2", "m3", "p4", "w5", "b6", "late"} <= seen


def test_large_world_offset_scan_equals_the_zero_offset_scan():
    big = np.array([5.0e5, 5.0e5, 0.0])
    R_road_sensor = R_from_rpy_deg(4.0, 10.0, 6.0)
    frames = []
    for off in (np.zeros(3), big):
        lidar = make_lidar(road_scene(offset=off), origin=np.array([0.0, 0.0, 6.0]) + off, seed=3)
        frames.append(lidar.scan(0.0, R_road_sensor, states(0.0, MOVING, off), states(0.1, MOVING, off)))
    a, b = frames
    np.testing.assert_array_equal(a.ring, b.ring)
    np.testing.assert_array_equal(a.label, b.label)
    assert (a.label == LABEL_VEHICLE).sum() > 100
    assert np.max(np.abs(a.points_sensor - b.points_sensor)) <= 1e-3


def test_sensor_effects_follow_their_parameters():
    h = 6.0
    scene = road_scene()
    clean = make_lidar(scene, origin=(0.0, 0.0, h)).scan(0.0, np.eye(3), NO_CARS, NO_CARS)
    # range noise: Gaussian, sigma as configured, along the beam
    sigma = 0.05
    noisy = make_lidar(scene, origin=(0.0, 0.0, h), range_noise_m=sigma, seed=1).scan(0.0, np.eye(3), NO_CARS,
                                                                                      NO_CARS)
    assert len(noisy) == len(clean)
    dr = np.linalg.norm(noisy.points_sensor, axis=1) - np.linalg.norm(clean.points_sensor, axis=1)
    n = len(dr)
    assert abs(dr.std() - sigma) < 5 * sigma / np.sqrt(2 * n) and abs(dr.mean()) < 5 * sigma / np.sqrt(n)
    # dropout: each return lost with probability p
    p = 0.3
    dropped = make_lidar(scene, origin=(0.0, 0.0, h), dropout=p, seed=2).scan(0.0, np.eye(3), NO_CARS, NO_CARS)
    kept = len(dropped) / len(clean)
    assert abs(kept - (1 - p)) < 5 * np.sqrt(p * (1 - p) / len(clean))
    # angle jitter: reported directions deviate by sigma per axis; ranges unchanged
    jit = 0.1
    jittered = make_lidar(scene, origin=(0.0, 0.0, h), angle_jitter_deg=jit, seed=4).scan(0.0, np.eye(3), NO_CARS,
                                                                                          NO_CARS)
    np.testing.assert_allclose(np.linalg.norm(jittered.points_sensor, axis=1),
                               np.linalg.norm(clean.points_sensor, axis=1), rtol=1e-5)
    u = clean.points_sensor / np.linalg.norm(clean.points_sensor, axis=1, keepdims=True)
    v = jittered.points_sensor / np.linalg.norm(jittered.points_sensor, axis=1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(np.sum(u * v, axis=1), -1, 1)))
    assert abs(np.sqrt(np.mean(ang**2)) - jit * np.sqrt(2)) < 0.05 * jit * np.sqrt(2)  # 2-D Gaussian
    # intensity: road reflectivity × |cos incidence| (= h / r on a flat road from height h) × range falloff
    r = np.linalg.norm(clean.points_sensor.astype(np.float64), axis=1)
    expected = REFLECTIVITY[LABEL_ROAD] * (h / r) * (INTENSITY_REF_RANGE_M / np.maximum(r, INTENSITY_REF_RANGE_M)) ** 2
    np.testing.assert_allclose(clean.intensity, expected, atol=1e-5)
    assert clean.intensity.dtype == np.float32 and 0 <= clean.intensity.min() and clean.intensity.max() <= 1


def test_same_seed_same_frame_and_background_cache():
    kw = {"range_noise_m": 0.03, "angle_jitter_deg": 0.02, "dropout": 0.1}
    scans = []
    for seed in (7, 7, 8):
        lidar = make_lidar(road_scene(), seed=seed, **kw)
        scans.append(lidar.scan(0.0, np.eye(3), states(0.0, MOVING), states(0.1, MOVING)))
    a, b, c = scans
    for field in ("points_sensor", "time_s", "ring", "intensity", "label", "instance"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert len(a) != len(c) or not np.array_equal(a.points_sensor, c.points_sensor)
    # the background is cast once per pose and recast after a bump
    lidar = make_lidar(road_scene())
    lidar.scan(0.0, np.eye(3), NO_CARS, NO_CARS)
    first = lidar._background
    lidar.scan(0.1, np.eye(3), NO_CARS, NO_CARS)
    assert lidar._background is first
    bumped = lidar.scan(0.2, R_from_rpy_deg(0.0, 1.0, 0.0), NO_CARS, NO_CARS)
    assert lidar._background is not first
    assert np.max(np.abs(bumped.points_sensor.astype(np.float64) @ R_from_rpy_deg(0.0, 1.0, 0.0).T[:, 2] + 6.0)) \
        <= 1e-3


def test_frames_are_identical_on_any_number_of_threads():
    """Same seed, 1, 2 or 3 ray-casting threads: the same frame bit for bit (a large frame's range noise is
    drawn on a pool thread beside the vehicle casts and its returns are written in one chunk per thread)."""
    kw = {"model": "ouster-os1-128", "columns": 1024, "range_noise_m": 0.03, "dropout": 0.05}
    lidars = [make_lidar(road_scene(), threads=n, seed=5, **kw) for n in (1, 2, 3)]
    assert [lidar.parallel_frame for lidar in lidars] == [False, True, True]  # 131,072 rays: split
    # a smaller frame is cast on one thread whatever sensor.threads asks: a second did not pay
    assert make_lidar(road_scene(), threads=2, seed=5, **{**kw, "columns": 512}).caster.threads == 1
    frames = [lidar.scan(0.0, R_from_rpy_deg(1.0, -2.0, 3.0), states(0.0, MOVING), states(0.1, MOVING))
              for lidar in lidars]
    assert (frames[0].label == LABEL_VEHICLE).sum() > 100
    for f in frames[1:]:
        for field in ("points_sensor", "time_s", "ring", "intensity", "label", "instance"):
            assert np.array_equal(getattr(frames[0], field), getattr(f, field)), field


@pytest.mark.parametrize("rows", [MOVING[:-1], MOVING], ids=["vehicles-beyond-min-range", "sensor-inside-a-bus"])
def test_range_noise_is_the_generators_normals_in_firing_order(rows):
    """The noise of return j is σ · the generator's j-th float32 standard normal, whether the draws are
    split around the vehicle casts (no vehicle near the sensor) or made at once (a bus around it)."""
    sigma, R, kw = 0.05, R_from_rpy_deg(0.5, 1.0, -2.0), {"model": "ouster-os1-128", "columns": 1024, "threads": 2}
    scene = road_scene(dome_m=150.0)
    clean = make_lidar(scene, **kw).scan(0.0, R, states(0.0, rows), states(0.1, rows))
    noisy = make_lidar(scene, range_noise_m=sigma, seed=11, **kw).scan(0.0, R, states(0.0, rows), states(0.1, rows))
    z = np.random.default_rng(11).standard_normal(len(clean), dtype=np.float32)
    assert len(noisy) == len(clean) and (clean.label == LABEL_VEHICLE).sum() > 100
    r_clean = np.linalg.norm(clean.points_sensor.astype(np.float64), axis=1)
    r_noisy = np.linalg.norm(noisy.points_sensor.astype(np.float64), axis=1)
    np.testing.assert_allclose(r_noisy, np.maximum(r_clean + sigma * z, 0.0), atol=1e-4)


def test_bad_sensor_values_are_one_line_errors():
    scene = road_scene()
    spec = get_sensor("ouster-os1-64")
    rng = np.random.default_rng(0)
    with pytest.raises(ScenarioError, match=r"^sensor.columns = 1000 is not supported by ouster-os1-64; "
                                            r"allowed: 512, 1024, 2048$"):
        Lidar(spec, SensorConfig(columns=1000), scene, box_templates(), np.zeros(3), np.eye(3), rng)
    with pytest.raises(ScenarioError, match=r"^sensor.rate_hz = 5.0 is outside the range of ouster-os1-64"):
        Lidar(spec, SensorConfig(rate_hz=5.0), scene, box_templates(), np.zeros(3), np.eye(3), rng)


def test_vehicle_track_interpolates_on_the_circle_and_extrapolates_singletons():
    a = states(0.0, [("x", "passenger", (0.0, 0.0, 0.0), 179.0, 10.0), ("gone", "truck", (5.0, 5.0, 0.0), 90.0, 20.0)])
    b = states(0.1, [("x", "passenger", (0.0, 0.0, 0.0), -179.0, 10.0), ("new", "bus", (9.0, 0.0, 0.0), 0.0, 12.0)])
    track = VehicleTrack.between(a, b)
    assert list(track.ids) == ["x", "gone", "new"]
    c, h, _ = track.poses(np.array([0.05]))
    assert abs(abs(np.degrees(h[0, 0])) - 180.0) < 1e-9  # through 180, not through 0
    np.testing.assert_allclose(c[0, 0], (a.centre_world[0] + b.centre_world[0]) / 2, atol=1e-12)
    np.testing.assert_allclose(c[0, 1], a.centre_world[1] + [0.0, 20.0 * 0.05, 0.0], atol=1e-12)  # along heading
    np.testing.assert_allclose(c[0, 2], b.centre_world[1] + [12.0 * -0.05, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(track.dims_m[2], [12.0, 2.5, 3.4])
