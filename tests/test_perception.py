"""Perception: GPS stages on synthetic numpy inputs, the whole pipeline on rendered views,
LPS, bad input, and the closed-loop switch.

References are independent of the code under test where possible: ``colorsys`` for
HSV, :func:`soijax.sim.cameras.backproject` for back-projection, a numpy voxel grid,
Open3D's own manifold checks, the simulator's true loop for the particles, and
:func:`soijax.graph.particle_attributes` for the handle particles. The scene is
rendered once per module (640×480, four views, depth noise).
"""

import colorsys

import numpy as np
import pytest

from soijax.perception import (
    Perception,
    PerceptionConfig,
    PerceptionError,
    as_views,
    global_particle_sampling,
    local_particle_sampling,
    observer,
    paper_rows,
    perceive,
)
from soijax.perception import stages as S
from soijax.perception.gps import PAPER_ROWS, checked_views
from soijax.sim import HostLoop
from soijax.sim import cameras as C  # noqa: I001  (GL backend before mujoco renders)

CFG = PerceptionConfig()


def _dist_to_curve(points, curve):
    """Distance from each point to the closed polyline ``curve``."""
    a, b = curve, np.roll(curve, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("pkj,kj->pk", points[:, None] - a[None], ab) / np.sum(ab * ab, 1), 0, 1)
    proj = a[None] + t[..., None] * ab[None]
    return np.min(np.linalg.norm(points[:, None] - proj, axis=2), axis=1)


@pytest.fixture(scope="module")
def scene():
    host = HostLoop()
    host.step(np.array([0.02, 0.01, 0.0, 0.1, -0.02, 0.0, 0.01, 0.0]))  # off the symmetric rest pose
    rig = C.camera_rig()
    frames = C.add_noise(C.render(host.model, host.data, rig), 7)
    return dict(
        host=host,
        rig=rig,
        frames=frames,
        vertices=host.loop_vertices(),
        handles=host.handle_positions(),
        grippers=host.gripper_pose(),
    )


@pytest.fixture(scope="module")
def gps(scene):
    return global_particle_sampling(scene["frames"], CFG, grippers=scene["grippers"])


@pytest.fixture(scope="module")
def lps(scene):
    return local_particle_sampling(scene["frames"], CFG, grippers=scene["grippers"])


# ------------------------------------------------------------------ stages, synthetic


def test_hsv_mask_matches_colorsys():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, size=(4000, 3), dtype=np.uint8)
    rgb[:50] = [230, 38, 25]  # the rim material, lit
    ranges = [S.HSVRange(340, 20, 0.5, 0.1), S.HSVRange(100, 140, 0.3, 0.2, 0.9, 0.8)]
    ref, edge = [], []
    for c in rgb:
        h, s, v = colorsys.rgb_to_hsv(*(c / 255.0))
        h *= 360
        ok = ((h >= 340) | (h <= 20)) and s >= 0.5 and v >= 0.1
        ok |= (100 <= h <= 140) and 0.3 <= s <= 0.9 and 0.2 <= v <= 0.8
        ref.append(ok)
        # colours on a box face to rounding (float32 here, float64 in colorsys) are not compared
        edge.append(
            min(abs(h - b) for b in (340, 20, 100, 140)) < 1e-3
            or min(abs(x - b) for x, b in ((s, 0.5), (v, 0.1), (s, 0.3), (s, 0.9), (v, 0.2), (v, 0.8))) < 1e-6
        )
    got = S.hsv_mask(rgb, ranges)
    keep = ~np.array(edge)
    assert keep.sum() > 3900
    np.testing.assert_array_equal(got[keep], np.array(ref)[keep])
    assert got[:50].all()
    a, b = S.hsv_masks(rgb.reshape(40, 100, 3), ranges[:1], ranges[1:])
    np.testing.assert_array_equal(a | b, got.reshape(40, 100))
    with pytest.raises(PerceptionError, match="uint8"):
        S.hsv_mask(rgb.astype(np.float32), ranges)


def test_backproject_matches_cameras(scene):
    f = scene["frames"][2]
    mask = f.depth > 0
    mask[:, ::2] = False
    pts, idx = S.backproject_pixels(f.depth, f.K, f.T_world_cam, mask)
    uv = np.stack([idx % f.depth.shape[1], idx // f.depth.shape[1]], axis=1)
    np.testing.assert_allclose(pts, C.backproject(f.depth, f, uv), atol=1e-9)


def test_icp_corrects_a_perturbed_camera(scene):
    """Two overlapping views (15° apart); camera 1's extrinsics off by 5 mm; ICP brings
    its points back to < 1.5 mm RMS."""
    host = scene["host"]
    rig = C.camera_rig(C.CameraConfig(azimuths=(45.0, 60.0), width=320, height=240))
    views, _ = checked_views(C.render(host.model, host.data, rig))
    masks = [S.hsv_mask(v[0], CFG.rim_boxes + CFG.handle_boxes) for v in views]
    T_true = views[1][3]
    T_bad = T_true.copy()
    T_bad[:3, 3] += [0.004, -0.003, 0.0]
    true1, _ = S.backproject_pixels(views[1][1], views[1][2], T_true, masks[1])

    def rms(T):
        D = T @ np.linalg.inv(T_true)
        return np.sqrt(np.mean(np.sum((true1 @ D[:3, :3].T + D[:3, 3] - true1) ** 2, axis=1)))

    bad = [views[0], views[1][:3] + (T_bad,)]
    assert rms(T_bad) == pytest.approx(0.005, rel=1e-6)
    reg = S.register(bad, masks, icp_max_distance=0.01, icp_voxel=0.002)
    assert rms(reg.transforms[1]) < 0.0015
    off = S.register(bad, masks)  # ICP off: the extrinsics as given
    np.testing.assert_array_equal(off.transforms[1], T_bad)
    assert len(reg.points) == len(off.points) == sum(np.sum((v[1] > 0) & m) for v, m in zip(views, masks))


def test_voxel_downsample_matches_numpy_grid():
    rng = np.random.default_rng(1)
    p = rng.random((3000, 3)) * [0.1, 0.05, 0.02]
    vs = 0.01
    got = S.voxel_downsample(p, vs)
    keys = np.floor((p - (p.min(0) - vs / 2)) / vs).astype(int)  # Open3D: grid origin half a voxel below the minimum
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.ravel()
    ref = np.stack([np.bincount(inv, p[:, i]) for i in range(3)], 1) / np.bincount(inv)[:, None]
    assert len(got) == len(ref)
    np.testing.assert_allclose(np.sort(got, axis=0), np.sort(ref, axis=0), atol=1e-12)


def test_remove_outliers_drops_far_points():
    rng = np.random.default_rng(2)
    cluster = rng.normal(0, 0.01, (500, 3))
    far = rng.normal(0, 0.01, (5, 3)) + [0.3, 0, 0]
    kept, idx = S.remove_outliers(np.concatenate([cluster, far]), k=20)
    assert not np.any(idx >= 500)
    assert len(kept) > 0.9 * 500
    with pytest.raises(PerceptionError, match="more than k"):
        S.remove_outliers(cluster[:10], k=20)


def _grid_patch(n=20, spacing=0.005, bump=True):
    u, v = np.meshgrid(np.arange(n) * spacing, np.arange(n) * spacing)
    z = 0.01 * np.sin(u * 40) * np.cos(v * 30) if bump else np.zeros_like(u)
    return np.stack([u.ravel(), v.ravel(), z.ravel()], axis=1)


def test_normals_face_the_viewpoint():
    p = _grid_patch(bump=False)
    n = S.estimate_normals(p, 0.015, viewpoints=[[0.05, 0.05, -1.0]])
    np.testing.assert_allclose(n, np.tile([0, 0, -1.0], (len(p), 1)), atol=1e-6)
    n = S.estimate_normals(p, 0.015)  # default: +z
    assert np.all(n[:, 2] > 0.999)


def test_ball_pivoting_gives_a_manifold_surface_of_the_right_area():
    p = _grid_patch(bump=False)
    n = np.tile([0, 0, 1.0], (len(p), 1))
    sp = S.mean_spacing(p)
    assert sp == pytest.approx(0.005)
    v, t = S.ball_pivoting(p, n, [1.5 * sp, 3 * sp])
    v, t = S.clean_mesh(v, t)
    assert S.is_manifold(v, t)
    # the square, less at most a few triangles that co-circular grid points leave out
    assert 0.92 * 0.095**2 < S.triangle_areas(v, t).sum() <= 0.095**2 + 1e-12
    with pytest.raises(PerceptionError, match="at least 4"):
        S.ball_pivoting(p[:3], n[:3], [0.01])
    with pytest.raises(PerceptionError, match="no triangle"):
        S.ball_pivoting(p, n, [0.1 * sp])  # balls far too small for the spacing


def test_clean_mesh_fixes_a_fan_and_rejects_a_bowtie():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1.0]])
    fan = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])  # three triangles on edge 0-1
    assert not S.is_manifold(v, fan)
    cv, ct = S.clean_mesh(v, fan)
    assert len(ct) == 2 and S.is_manifold(cv, ct)
    bow_v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [-1, 0, 0], [-1, -1, 0.0]])
    bowtie = np.array([[0, 1, 2], [0, 3, 4]])  # two triangles meeting at one vertex only
    assert not S.is_manifold(bow_v, bowtie)
    with pytest.raises(PerceptionError, match="cleanup left 0 of 2 triangles"):
        S.clean_mesh(bow_v, bowtie)
    with pytest.raises(PerceptionError, match="indices"):
        S.clean_mesh(v, np.array([[0, 1, 7]]))


def test_sample_mesh_is_uniform_and_even():
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.0]])
    t = np.array([[0, 1, 2], [0, 2, 3]])
    uni = S.sample_mesh(v, t, 4000, "uniform", seed=0)
    assert uni.shape == (4000, 3) and np.all((uni >= -1e-12) & (uni <= 1 + 1e-12))
    quadrants = np.bincount((uni[:, 0] > 0.5) * 2 + (uni[:, 1] > 0.5), minlength=4)
    assert np.all(np.abs(quadrants - 1000) < 120)  # ~4 sigma
    pois = S.sample_mesh(v, t, 64, "poisson", seed=0)
    iid = S.sample_mesh(v, t, 64, "uniform", seed=0)

    def min_gap(q):
        d = np.linalg.norm(q[:, None] - q[None], axis=2)
        return d[~np.eye(len(q), dtype=bool)].min()

    assert min_gap(pois) > 2 * min_gap(iid)
    np.testing.assert_array_equal(pois, S.sample_mesh(v, t, 64, "poisson", seed=0))  # seeded


def test_handles_and_handle_particles_match_the_graph_module():
    import jax.numpy as jnp

    from soijax.graph import particle_attributes

    rng = np.random.default_rng(3)
    true = np.array([[0.15, 0.0, 0.5], [-0.15, 0.01, 0.5]])
    pts = np.concatenate([h + rng.normal(0, 0.005, (40, 3)) for h in true])
    h = S.locate_handles(pts)
    np.testing.assert_allclose(h, true, atol=0.004)
    np.testing.assert_allclose(S.locate_handles(pts, reference=true[::-1]), true[::-1], atol=0.004)
    with pytest.raises(PerceptionError, match="only one handle"):
        S.locate_handles(pts[:40])
    particles = rng.uniform(-0.2, 0.2, (300, 3)) * [1, 1, 0.1] + [0, 0, 0.5]
    arm = S.handle_arms(particles, true, 0.06)
    attrs = np.asarray(particle_attributes(jnp.asarray(particles), jnp.asarray(true), 0.06))
    np.testing.assert_array_equal(arm, np.argmax(attrs, 1) - 1)
    assert 0 < np.sum(arm >= 0) < len(arm)


# ----------------------------------------------------------------- GPS on the scene


def test_gps_particles_lie_on_the_true_loop(scene, gps):
    assert isinstance(gps, Perception) and gps.notes == ()
    p = gps.particles
    assert p.shape == (CFG.n_particles, 3) and np.all(np.isfinite(p))
    d = _dist_to_curve(p, scene["vertices"])
    # the particles lie on the visible tube surface, 6 mm from the centre line
    assert d.max() < 0.012 and np.median(d) < 0.008
    # and cover the whole loop: no true centre-line point is far from a particle
    truth = scene["host"].particles(200)
    gap = np.min(np.linalg.norm(truth[:, None] - p[None], axis=2), axis=1)
    assert gap.max() < 0.04


def test_gps_mesh_is_manifold_and_handles_are_found(scene, gps):
    assert len(gps.triangles) > 100 and S.is_manifold(gps.vertices, gps.triangles)
    assert 200 < len(gps.cloud) < 2000  # the paper's "typically around 500 points"
    np.testing.assert_allclose(gps.handles, scene["handles"], atol=0.02)  # ordered as the grippers
    np.testing.assert_array_equal(gps.handle_arm, S.handle_arms(gps.particles, gps.handles, CFG.handle_radius))
    assert set(np.unique(gps.handle_arm[gps.handle_mask])) == {0, 1}
    d = np.linalg.norm(gps.particles[:, None] - gps.handles[None], axis=2).min(1)
    np.testing.assert_array_equal(gps.handle_mask, d < CFG.handle_radius)


def test_gps_timings_cover_the_paper_rows(gps):
    for stages in PAPER_ROWS.values():
        for s in stages:
            assert gps.timings[s] >= 0
    rows = paper_rows(gps.timings)
    assert set(rows) == set(PAPER_ROWS) and sum(rows.values()) < 2000


def test_filtering_in_image_equals_algorithm_1_order(scene, gps):
    import dataclasses

    full = global_particle_sampling(
        scene["frames"], dataclasses.replace(CFG, filter_in_image=False), grippers=scene["grippers"]
    )
    np.testing.assert_allclose(full.cloud, gps.cloud, atol=1e-12)
    np.testing.assert_allclose(full.particles, gps.particles, atol=1e-12)


def test_stacked_arrays_and_lps_interface(scene, gps, lps):
    f = scene["frames"]
    views = as_views(
        np.stack([x.rgb for x in f]), np.stack([x.depth for x in f]), f[0].K, np.stack([x.T_world_cam for x in f])
    )
    again = perceive(views, CFG, "gps", grippers=scene["grippers"])
    np.testing.assert_array_equal(again.particles, gps.particles)
    assert lps.particles.shape == (CFG.n_particles, 3) and len(lps.triangles) == 0
    assert _dist_to_curve(lps.particles, scene["vertices"]).max() < 0.025
    np.testing.assert_allclose(lps.handles, gps.handles)
    with pytest.raises(ValueError, match="unknown perception method"):
        perceive(views, CFG, "nope")


# ------------------------------------------------------------------------ bad input


def _with(frames, i, **kw):
    return [f._replace(**kw) if j == i else f for j, f in enumerate(frames)]


def test_no_soi_pixels(scene):
    grey = [f._replace(rgb=np.full_like(f.rgb, 128)) for f in scene["frames"]]
    with pytest.raises(PerceptionError, match="no SOI pixels"):
        global_particle_sampling(grey, CFG)
    with pytest.raises(PerceptionError, match="no SOI pixels"):
        local_particle_sampling(grey, CFG)


def test_too_few_points(scene):
    frames = [f._replace(depth=np.zeros_like(f.depth)) for f in scene["frames"]]
    f = scene["frames"][0]  # depth only on a 4×4 pixel patch of the rim in view 0
    m = S.hsv_mask(f.rgb, CFG.rim_boxes) & (f.depth > 0)
    v, u = np.argwhere(m)[len(np.argwhere(m)) // 2]
    d = np.zeros_like(f.depth)
    d[v - 2 : v + 2, u - 2 : u + 2] = f.depth[v - 2 : v + 2, u - 2 : u + 2]
    frames[0] = f._replace(depth=d)
    with pytest.raises(PerceptionError, match="too few SOI points"):
        global_particle_sampling(frames, CFG, grippers=scene["grippers"])


def test_camera_without_depth_is_skipped_with_a_note(scene, gps):
    frames = _with(scene["frames"], 1, depth=np.zeros_like(scene["frames"][1].depth))
    r = global_particle_sampling(frames, CFG, grippers=scene["grippers"])
    assert len(r.notes) == 1 and "view 1" in r.notes[0] and "no valid depth" in r.notes[0]
    assert _dist_to_curve(r.particles, scene["vertices"]).max() < 0.015
    nodepth = [f._replace(depth=np.zeros_like(f.depth)) for f in scene["frames"]]
    with pytest.raises(PerceptionError, match="none of the 4 views has any valid depth"):
        global_particle_sampling(nodepth, CFG)


def test_nan_depth_is_missing_depth(scene):
    rng = np.random.default_rng(4)
    frames = []
    for f in scene["frames"]:
        d = f.depth.copy()
        d[rng.random(d.shape) < 0.3] = np.nan
        d[rng.random(d.shape) < 0.01] = -1.0
        frames.append(f._replace(depth=d))
    r = global_particle_sampling(frames, CFG, grippers=scene["grippers"])
    assert np.all(np.isfinite(r.particles)) and np.all(np.isfinite(r.cloud))
    assert _dist_to_curve(r.particles, scene["vertices"]).max() < 0.015
    all_nan = _with(scene["frames"], 0, depth=np.full_like(scene["frames"][0].depth, np.nan))
    assert "view 0: no valid depth" in global_particle_sampling(all_nan, CFG).notes[0]


def test_malformed_views(scene):
    f = scene["frames"][0]
    with pytest.raises(PerceptionError, match="does not match"):
        global_particle_sampling(_with(scene["frames"], 0, depth=f.depth[:-1]), CFG)
    with pytest.raises(PerceptionError, match="not a rotation"):
        global_particle_sampling(_with(scene["frames"], 2, T_world_cam=2 * f.T_world_cam), CFG)
    with pytest.raises(PerceptionError, match="uint8"):
        global_particle_sampling(_with(scene["frames"], 0, rgb=f.rgb.astype(float)), CFG)
    with pytest.raises(PerceptionError, match="no camera views"):
        global_particle_sampling([], CFG)
    with pytest.raises(PerceptionError, match="NaN"):
        S.voxel_downsample(np.array([[0.0, 0, np.nan]]), 0.01)


def test_unfixable_mesh_raises_or_falls_back(scene, monkeypatch):
    import dataclasses

    def refuse(v, t, rounds):
        raise PerceptionError("mesh still non-manifold after 5 cleanup rounds")

    monkeypatch.setattr(S, "clean_mesh", refuse)
    with pytest.raises(PerceptionError, match="non-manifold"):
        global_particle_sampling(scene["frames"], CFG)
    r = global_particle_sampling(
        scene["frames"], dataclasses.replace(CFG, mesh_fallback="points"), grippers=scene["grippers"]
    )
    assert any("sampled from the point cloud" in n for n in r.notes) and len(r.triangles) == 0
    assert r.particles.shape == (CFG.n_particles, 3)
    assert _dist_to_curve(r.particles, scene["vertices"]).max() < 0.015


def test_hidden_handles_fall_back_to_the_grippers(scene):
    no_blue = dataclasses_replace(CFG, handle_hsv=())
    with pytest.raises(PerceptionError, match="no handle-coloured pixels"):
        global_particle_sampling(scene["frames"], no_blue)
    r = global_particle_sampling(scene["frames"], no_blue, grippers=scene["grippers"])
    np.testing.assert_allclose(r.handles, scene["grippers"][:, :3])
    assert any("gripper positions" in n for n in r.notes)


def test_config_round_trips_through_the_command_line_and_dicts():
    import argparse

    from soijax import config as cfg_lib

    ap = argparse.ArgumentParser()
    cfg_lib.add_options(ap, "perception", CFG)
    args = ap.parse_args(["--perception.rim_hsv", "330,15,0.4,0.2", "--perception.voxel_size", "0.006"])
    c = cfg_lib.from_options(args, "perception", CFG)
    assert c.rim_boxes == (S.HSVRange(330, 15, 0.4, 0.2, 1.0, 1.0),) and c.voxel_size == 0.006
    assert cfg_lib.from_dict(PerceptionConfig, cfg_lib.to_dict(c)) == c
    two = PerceptionConfig(rim_hsv=[S.HSVRange(340, 20), (0, 10, 0.2, 0.2, 1, 1)])
    assert len(two.rim_boxes) == 2 and two.rim_boxes[0].sat_min == 0.5
    with pytest.raises(ValueError, match="6 numbers per HSV box"):
        PerceptionConfig(handle_hsv=(1.0, 2.0, 3.0))


def dataclasses_replace(cfg, **kw):
    import dataclasses

    return dataclasses.replace(cfg, **kw)


# ---------------------------------------------------------------------- closed loop


def test_observer_renders_host_and_mjx_plants_alike(scene):
    """The observer perceives a HostLoop and an MjxLoop in the same state alike."""
    from soijax import costs
    from soijax.sim import MjxLoop

    host = scene["host"]
    plant = MjxLoop(host.params, host.sim)  # no XLA compile: set_state runs in C MuJoCo
    plant.set_state(host.state())

    a, b = observer(seed=3), observer(seed=3)
    pa, pb = a(host), b(plant)
    # mjx data is float32: the same views to rounding, so the same cloud to < 1 mm (the
    # particles, a discrete selection from it, may shift by a few mm)
    assert float(costs.chamfer_mean(a.last.cloud, b.last.cloud, squared=False)) < 0.001
    assert costs.exact_emd(pa, pb) < 0.01
    assert a.calls == 1 and a.last.particles is pa
    assert _dist_to_curve(pa, scene["vertices"]).max() < 0.015
    assert not np.array_equal(a(host), pa)  # the next call draws new depth noise


@pytest.mark.slow
def test_closed_loop_on_perceived_particles():
    """run_episode(perception=...) plans on perceived particles (tiny planner, 2 steps);
    the configuration of tests/test_closed_loop.py, so the solve comes from the cache."""
    import jax

    from soijax import costs
    from soijax.control import Controller, run_episode
    from soijax.models import gnn as model_lib
    from soijax.planning import CostConfig, PlannerConfig

    n = 32
    model = model_lib.ModelConfig(hidden=32, propagation_steps=1, history=2)
    controller = Controller(
        model,
        model_lib.init_params(model, jax.random.PRNGKey(0), n),
        PlannerConfig(samples=16, refine=2, lbfgs_steps=2, horizon=3, linesearch="none"),
        cost=CostConfig(sinkhorn_iterations=10),
    )
    plant = HostLoop()
    truth0 = plant.particles(n)
    target = truth0 + [0.02, 0.0, 0.0]
    log = run_episode(plant, controller, target, 2, n, perception=PerceptionConfig())
    assert log.observed.shape == (3, n, 3) and np.all(np.isfinite(log.observed))
    # the planner saw perceived particles: close to the ground truth, never equal
    assert not np.allclose(log.observed[0], truth0)
    assert costs.exact_emd(log.observed[0], truth0) < 0.02
    assert costs.exact_emd(log.observed[-1], plant.particles(n)) < 0.02
    # what the log reports is the simulator's state, and the distance is measured on it
    np.testing.assert_array_equal(log.particles[0], truth0)
    np.testing.assert_array_equal(log.particles[-1], plant.particles(n))
    np.testing.assert_allclose(log.distance[-1], costs.hybrid_metric(plant.particles(n), target), rtol=1e-6)


def test_package_exports_perception_lazily():
    """``soijax.PerceptionConfig`` works; neither ``import soijax`` nor the config loads Open3D."""
    import subprocess
    import sys

    code = (
        "import sys, soijax; assert 'open3d' not in sys.modules; "
        "assert soijax.PerceptionConfig is soijax.perception.PerceptionConfig; "
        "assert soijax.perceive is soijax.perception.perceive; assert 'open3d' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
