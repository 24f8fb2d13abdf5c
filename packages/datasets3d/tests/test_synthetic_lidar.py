"""The ray caster against a brute-force ray–triangle solve and against the analytic ground plane."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from apro3d.datasets3d.synthetic.lidar import GROUND_ID, NO_HIT, LidarConfig, TriangleScene, cast_rays, scan
from apro3d.datasets3d.synthetic.meshes import build_mesh


def _objects(rng):
    kinds = ["car", "pedestrian", "cyclist", "wall", "pole", "bush", "trailer"]
    sizes = {"car": (4.0, 1.7, 1.5), "pedestrian": (0.8, 0.6, 1.75), "cyclist": (1.8, 0.6, 1.7),
             "wall": (8.0, 0.5, 3.0), "pole": (1.0, 0.3, 5.0), "bush": (1.5, 1.2, 1.0),
             "trailer": (4.5, 2.0, 2.5)}
    meshes = []
    for i, kind in enumerate(kinds):
        m = build_mesh(kind, sizes[kind], rng)
        angle = 2 * np.pi * i / len(kinds)
        t = trimesh.transformations.rotation_matrix(rng.uniform(-np.pi, np.pi), [0, 0, 1])
        t[:3, 3] = (8 * np.cos(angle), 8 * np.sin(angle), -1.7)
        m.apply_transform(t)
        meshes.append(m)
    backdrop = build_mesh("wall", (0.5, 12.0, 6.0), rng)  # behind the car: seen only around it
    backdrop.apply_translation([14.0, 0.0, -1.7])
    meshes.append(backdrop)
    return meshes


def first_hits_total(hit_obj):
    return int((hit_obj >= 0).sum())


def _random_directions(rng, n):
    d = rng.normal(size=(n, 3))
    d[:, 2] = np.abs(d[:, 2]) * -0.3  # mostly sideways and down, towards the objects
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_first_hits_match_brute_force_solve():
    rng = np.random.default_rng(0)
    meshes = _objects(rng)
    scene = TriangleScene.from_meshes(meshes, ground=(0.0, 0.0, -1000.0))  # ground out of range
    dirs = _random_directions(rng, 1200).reshape(12, 100, 3)
    origin = np.array([0.0, 0.0, 0.0])
    res = cast_rays(scene, origin, dirs, max_range=100.0)

    # oracle: every ray against every triangle (no culling), by solving o + t d = v0 + u e1 + v e2
    tris = np.concatenate([np.asarray(m.triangles) for m in meshes])
    owner = np.repeat(np.arange(len(meshes)), [len(m.faces) for m in meshes])
    flat = dirs.reshape(-1, 3)
    v0, e1, e2 = tris[:, 0], tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    mats = np.stack([np.broadcast_to(-flat[:, None], (len(flat), len(tris), 3)),
                     np.broadcast_to(e1, (len(flat), len(tris), 3)),
                     np.broadcast_to(e2, (len(flat), len(tris), 3))], axis=-1)
    rhs = np.broadcast_to(origin - v0, (len(flat), len(tris), 3))
    ok = np.abs(np.linalg.det(mats)) > 1e-12
    tuv = np.full((len(flat), len(tris), 3), np.nan)
    tuv[ok] = np.linalg.solve(mats[ok], rhs[ok][..., None])[..., 0]
    t, u, v = tuv[..., 0], tuv[..., 1], tuv[..., 2]
    hits = ok & (t > 1e-9) & (t < 100.0) & (u >= 0) & (v >= 0) & (u + v <= 1)
    tt = np.where(hits, t, np.inf)
    best = tt.argmin(axis=1)
    dist = tt[np.arange(len(flat)), best]
    hit_obj = np.where(np.isfinite(dist), owner[best], NO_HIT)
    ours_t = res.distance.reshape(-1)
    ours_id = res.hit_id.reshape(-1)
    assert (hit_obj != NO_HIT).sum() > 150  # the test sees many hits
    agree = (ours_id == hit_obj)
    assert agree.mean() > 0.998, f"{(~agree).sum()} rays disagree"
    both = agree & (hit_obj != NO_HIT)
    np.testing.assert_allclose(ours_t[both], dist[both], atol=1e-6)

    # per-object crossing counts: rays that hit the object wherever it lies along the ray
    crossing = np.array([hits[:, owner == o].any(axis=1).sum() for o in range(len(meshes))])
    assert np.abs(res.crossing - crossing).max() <= 0.002 * len(flat)
    assert crossing.sum() > first_hits_total(hit_obj)  # some rays cross an object behind another
    first = np.bincount(hit_obj[hit_obj >= 0], minlength=len(meshes))
    assert np.abs(res.first - first).max() <= 0.002 * len(flat)
    assert np.all(res.first <= res.crossing)


def test_ground_plane_hits_are_on_the_plane():
    ground = np.array([0.02, -0.01, -1.73])
    scene = TriangleScene.from_meshes([], ground=ground)
    cfg = LidarConfig(azimuth_step_deg=5.0)
    dirs = cfg.directions()
    origin = np.array([1.0, 2.0, 0.3])
    res = cast_rays(scene, origin, dirs, max_range=cfg.max_range)
    hit = res.hit_id == GROUND_ID
    p = origin + dirs[hit] * res.distance[hit][:, None]
    np.testing.assert_allclose(p[:, 2], ground[0] * p[:, 0] + ground[1] * p[:, 1] + ground[2], atol=1e-9)
    # a ray going up never reaches the ground; one going steeply down always does within range
    up = dirs[..., 2] > 0.05
    assert np.all(res.hit_id[up] == NO_HIT)
    steep = dirs[..., 2] < -0.2
    assert np.all(res.hit_id[steep] == GROUND_ID)
    assert np.all(np.isinf(res.distance[res.hit_id == NO_HIT]))


def test_directions_follow_the_hdl64e_layout():
    cfg = LidarConfig.hdl64e(azimuth_step_deg=0.5)
    d = cfg.directions()
    assert d.shape == (64, 720, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0)
    elev = np.rad2deg(np.arcsin(d[:, 0, 2]))
    assert elev[0] == pytest.approx(2.0) and elev[-1] == pytest.approx(-24.8)
    assert np.all(np.diff(elev) < 0)
    az = np.rad2deg(np.arctan2(d[0, :, 1], d[0, :, 0]))
    np.testing.assert_allclose(np.diff(np.unwrap(az, period=360)), 0.5, atol=1e-9)
    partial = LidarConfig(azimuth_step_deg=1.0, azimuth_range_deg=(-45.0, 45.0)).directions()
    assert partial.shape[1] == 91
    h32 = LidarConfig.hdl32e()
    assert len(h32.elevations_deg) == 32


@pytest.mark.parametrize("kwargs, match", [
    ({"azimuth_step_deg": 0.0}, "azimuth_step_deg"),
    ({"elevations_deg": ()}, "elevations_deg"),
    ({"azimuth_range_deg": (10.0, -10.0)}, "azimuth_range_deg"),
    ({"dropout": 1.0}, "dropout"),
    ({"min_range": 5.0, "max_range": 2.0}, "min_range"),
    ({"range_noise_std": -1.0}, "range_noise_std"),
])
def test_config_errors_name_the_argument(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LidarConfig(**kwargs)


def test_scan_noise_dropout_and_intensity():
    rng = np.random.default_rng(3)
    meshes = _objects(rng)
    scene = TriangleScene.from_meshes(meshes, ground=(0.0, 0.0, -1.73))
    pose = np.eye(4)
    exact = LidarConfig(azimuth_step_deg=1.0, range_noise_std=0.0, dropout=0.0, far_dropout=0.0,
                        intensity_noise_std=0.0)
    pts, ids, res = scan(scene, pose, exact, rng, np.full(len(meshes), 0.5))
    # without noise the points lie exactly at the cast distance; grazing returns may still drop out
    assert np.all(np.linalg.norm(pts[:, :3], axis=1) > exact.min_range)
    assert np.all((pts[:, 3] >= 0) & (pts[:, 3] <= 0.99))
    assert len(pts) <= int((res.hit_id != NO_HIT).sum())
    assert len(pts) > 0.8 * int((res.hit_id != NO_HIT).sum())
    noisy = LidarConfig(azimuth_step_deg=1.0, dropout=0.3)
    pts2, ids2, _ = scan(scene, pose, noisy, np.random.default_rng(3), np.full(len(meshes), 0.5))
    assert len(pts2) < 0.8 * len(pts)
    # the same generator state gives the same sweep
    pts3, _, _ = scan(scene, pose, noisy, np.random.default_rng(3), np.full(len(meshes), 0.5))
    np.testing.assert_array_equal(pts2, pts3)
    with pytest.raises(ValueError, match="reflectivity"):
        scan(scene, pose, noisy, rng, np.ones(2))
    with pytest.raises(ValueError, match="sensor_pose"):
        scan(scene, np.eye(3), noisy, rng, np.ones(len(meshes)))
