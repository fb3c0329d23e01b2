"""Object presets (bag, collar, hem) and shape categories (LO, RO, SO), on C MuJoCo only.

What the presets measure at rest (``HostLoop``, see ``soijax.sim.objects``): sag below
the grippers / radius 0.65 (bag), 0.72 (collar), 0.33 (hem); closing gap over 30
random feasible actions at most ~0.2 mm (bag, collar) and ~0.5 mm (hem). After the
same relative action (grippers to 40 % of the loop's half length, mirrored yaw 0.5 rad)
the Procrustes distance to the built circle is 0.34 (hem), 0.47 (bag), 0.51 (collar).
"""

import numpy as np
import pytest

from soijax.constraints import Bounds, is_feasible
from soijax.scene import SceneSpec
from soijax.sim import HostLoop, LoopParams, SimParams, build_mjcf, rest_vertices
from soijax.sim.host import resample_closed_np
from soijax.sim.objects import MAX_LINKS, PRESETS, ObjectPreset, gravity_bending_number, preset, scaled_bounds
from soijax.tasks import shapes
from soijax.tasks.shapes import CATEGORIES, classify, descriptor, elongation, find_grippers, gripper_axis

NAMES = ("bag", "collar", "hem")


@pytest.fixture(scope="module")
def plants():
    return {n: HostLoop(preset(n).loop, preset(n).sim) for n in NAMES}


def _random_action(rng, bounds, grippers, tries=64):
    """Uniform in the weighted step ball, rejected until feasible (zero if none is)."""
    for _ in range(tries):
        u = rng.normal(size=8)
        a = bounds.eps * 0.999 * rng.uniform() ** (1 / 8) * u / np.linalg.norm(u) / bounds.weights
        if is_feasible(bounds, grippers, a[None]):
            return a
    return np.zeros(8)


def _procrustes(x, y):
    """RMS distance between ordered point sets after removing translation, scale and rotation."""
    x, y = x - x.mean(0), y - y.mean(0)
    x, y = x / np.sqrt((x**2).sum(1).mean()), y / np.sqrt((y**2).sum(1).mean())
    u, _, vt = np.linalg.svd(x.T @ y)
    r = u @ np.diag([1, 1, np.sign(np.linalg.det(u @ vt))]) @ vt
    return float(np.sqrt(((x @ r - y) ** 2).sum(1).mean()))


def _sag(plant):
    return float(plant.gripper_pose()[:, 2].mean() - plant.particles()[:, 2].min())


# ----------------------------------------------------------------------------- presets


def test_preset_lookup_and_limits():
    assert tuple(PRESETS) == NAMES
    for n in NAMES:
        p = preset(n)
        assert isinstance(p, ObjectPreset) and p.name == n and p.description
        assert p.loop.n_links % 4 == 0 and p.loop.n_links <= MAX_LINKS
        assert p.bounds.d_ub < p.length / 2  # below the taut distance
        assert "<mujoco" in build_mjcf(p.loop, p.sim)
    assert preset(" Collar ") is PRESETS["collar"]
    with pytest.raises(ValueError, match="bag, collar, hem"):
        preset("sock")
    with pytest.raises(ValueError, match="n_links"):
        ObjectPreset("big", LoopParams(n_links=28), SimParams(), Bounds(), "too deep for MJX")


def test_a_preset_builds_its_scene_record():
    for n in NAMES:
        p = preset(n)
        assert p.scene(32) == SceneSpec(loop=p.loop, sim=p.sim, bounds=p.bounds, n_particles=32, object=n)
    assert preset("bag").scene() == SceneSpec(object="bag")


def test_bag_is_the_default_scene_and_others_scale():
    bag = preset("bag")
    assert bag.loop == LoopParams() and bag.sim == SimParams() and bag.bounds == Bounds()
    for n in ("collar", "hem"):
        p = preset(n)
        s = p.length / bag.length
        for f in ("eps", "d_lb", "d_ub", "rot_radius"):
            assert getattr(p.bounds, f) == pytest.approx(getattr(bag.bounds, f) * s, abs=1e-4)
        assert p.bounds == scaled_bounds(p.loop)
    # real-world scale: bag rim ~0.9 m, collar ~0.45-0.5 m, hem ~1.0 m
    assert 0.85 < bag.length < 1.0 and 0.45 <= preset("collar").length <= 0.5 and 0.95 < preset("hem").length < 1.05
    assert preset("collar").loop.mass < bag.loop.mass < preset("hem").loop.mass


@pytest.mark.parametrize("name", NAMES)
def test_preset_simulates_stably(plants, name):
    p, plant = preset(name), plants[name]
    rng = np.random.default_rng(0)
    plant.reset()
    g0 = plant.gripper_pose()
    actions = []
    for _ in range(30):
        a = _random_action(rng, p.bounds, plant.gripper_pose())
        actions.append(a)
        plant.step(a)
        assert np.max(plant.closing_residual()) < 1e-3
        assert np.all(np.isfinite(plant.particles()))
        assert np.max(np.linalg.norm(plant.handle_positions() - plant.gripper_pose()[:, :3], axis=1)) < 1e-3
    assert is_feasible(p.bounds, g0, np.array(actions))
    assert np.count_nonzero(np.abs(np.array(actions)).sum(1)) >= 25  # the sampler really moved
    plant.reset()
    # the rest pose is settled: one more zero action moves nothing by more than 0.1 mm
    x0 = plant.particles()
    plant.step(np.zeros(8))
    assert np.max(np.abs(plant.particles() - x0)) < 1e-4
    plant.reset()


def test_presets_differ_in_sag_and_stiffness(plants):
    for n in NAMES:
        plants[n].reset()
    sag = {n: _sag(plants[n]) / preset(n).loop.radius for n in NAMES}
    assert sag["collar"] > sag["bag"] > sag["hem"]
    assert sag["collar"] > 1.8 * sag["hem"]
    g = {n: gravity_bending_number(preset(n).loop) for n in NAMES}
    assert g["collar"] > g["bag"] > 1 > g["hem"]

    # Same relative action (to 40 % of the half length, mirrored yaw 0.5 rad): the stiff
    # hem stays closest to its rest shape (the built circle its springs pull towards).
    dev = {}
    for n in NAMES:
        p, plant = preset(n), plants[n]
        plant.reset()
        for a in shapes.target_actions(plant.gripper_pose(), p.bounds, 0.4 * p.length / 2, 0.5):
            plant.step(a)
        dev[n] = _procrustes(plant.particles(), resample_closed_np(rest_vertices(p.loop), 64))
        plant.reset()
    assert dev["hem"] < dev["bag"] < dev["collar"]
    assert dev["hem"] < 0.8 * dev["collar"]


# ----------------------------------------------------------------------------- shapes


def _ellipse(a, b, n=64, rot=np.eye(3), centre=(0.1, -0.2, 0.5), phase=0.0):
    t = np.linspace(0, 2 * np.pi, 2000, endpoint=False) + phase
    dense = np.stack([a * np.cos(t), b * np.sin(t), np.zeros_like(t)], axis=1)
    return resample_closed_np(dense, n) @ rot.T + np.asarray(centre)


def _rotation(rng, max_tilt=0.4):
    """A rotation: random yaw, then a tilt of at most ``max_tilt`` rad about a random horizontal axis."""
    yaw = rng.uniform(-np.pi, np.pi)
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    k = np.array([np.cos(rng.uniform(0, 2 * np.pi)), np.sin(rng.uniform(0, 2 * np.pi)), 0.0])
    k /= np.linalg.norm(k)
    th = rng.uniform(0, max_tilt)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return (np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K) @ rz


@pytest.mark.parametrize("ratio", [1.0, 1.1, 1.2, 1.4, 2.0, 3.0])
def test_descriptor_and_classify_on_synthetic_ellipses(ratio):
    rng = np.random.default_rng(int(ratio * 10))
    for _ in range(3):
        rot = _rotation(rng)
        b = 0.08
        pts = _ellipse(ratio * b, b, rot=rot, phase=rng.uniform(0, 1))
        for ordered in (True, False):
            d = descriptor(pts if ordered else rng.permutation(pts), ordered=ordered)
            assert d.aspect == pytest.approx(ratio, rel=0.01)
            assert d.major == pytest.approx(2 * ratio * b, rel=0.01) and d.minor == pytest.approx(2 * b, rel=0.01)
            assert abs(d.normal @ rot[:, 2]) > 0.9999 and d.normal[2] > 0
            if ratio > 1.05:
                assert abs(d.major_axis @ rot[:, 0]) > 0.99
        along, across = rot[:, 0], rot[:, 1]  # grippers along / across the major axis
        want_long, want_short = ("RO", "RO") if ratio < 1.25 else ("LO", "SO")
        assert classify(pts, along) == want_long
        assert classify(pts, across) == want_short
        # a gripper axis off the plane is projected on it first
        assert classify(pts, along + 0.5 * rot[:, 2]) == want_long
        assert elongation(pts, along) == pytest.approx(ratio, rel=0.01)
        assert elongation(pts, across) == pytest.approx(1 / ratio, rel=0.01)
    # default axis: the chord from particle 0 to particle n/2 (here the major axis)
    assert classify(_ellipse(2 * b, b)) == "LO" and classify(_ellipse(b, 2 * b)) == "SO"
    with pytest.raises(ValueError, match="normal"):
        classify(_ellipse(2 * b, b), np.array([0.0, 0.0, 1.0]))


def test_descriptor_of_a_sagging_loop_faces_up(plants):
    """Grippers close on the bag: the loop sags as deep as it is narrow, the opening still faces up."""
    p, plant = preset("bag"), plants["bag"]
    plant.reset()
    for a in shapes.target_actions(plant.gripper_pose(), p.bounds, p.bounds.d_lb * 1.002, 0.0):
        plant.step(a)
    x, g = plant.particles(), plant.gripper_pose()
    plant.reset()
    d = descriptor(x)
    assert d.tilt_deg < 1.0
    assert classify(x, gripper_axis(g)) == "SO" and classify(x) == "SO"


@pytest.mark.parametrize("name", NAMES)
def test_find_grippers_reaches_every_category(plants, name):
    p, plant = preset(name), plants[name]
    plant.reset()
    g0 = plant.gripper_pose()
    elong = {}
    for cat in CATEGORIES:
        plan = find_grippers(name, cat)
        assert plan.category == cat
        assert is_feasible(p.bounds, g0, plan.actions)
        assert np.all(plan.actions[-3:] == 0)  # it ends settling
        # replay from rest on an independent plant: same shape, same class
        plant.reset()
        for a in plan.actions:
            plant.step(a)
        x, g = plant.particles(), plant.gripper_pose()
        np.testing.assert_allclose(x, plan.particles, atol=1e-9)
        assert classify(x, gripper_axis(g)) == cat
        assert classify(x) == cat  # the particle-order axis agrees
        assert np.linalg.norm(g[0, :3] - g[1, :3]) == pytest.approx(plan.separation, abs=1e-9)
        assert plan.descriptor.tilt_deg <= 30 and plan.residual < 5e-4
        elong[cat] = plan.elongation
    plant.reset()
    assert elong["SO"] < 1 / (1.25 * 1.1) < elong["RO"] < 1.25 * 1.1 < elong["LO"]
    sep = {c: find_grippers(name, c).separation for c in CATEGORIES}
    assert sep["SO"] < sep["RO"] < sep["LO"]  # short: close together; long: pulled apart


def test_find_grippers_with_a_plant_factory_and_errors():
    p = preset("bag")
    plan = find_grippers(lambda: HostLoop(p.loop, p.sim), "LO", bounds=p.bounds, separations=[0.3, 0.35], yaws=[0.0])
    assert plan.category == "LO" and plan.separation == pytest.approx(0.35)
    with pytest.raises(ValueError, match="no SO"):
        find_grippers("bag", "SO", separations=[0.3, 0.35], yaws=[0.0])
    with pytest.raises(ValueError, match="LO, RO, SO"):
        find_grippers("bag", "XL")
    with pytest.raises(ValueError, match="bounds"):
        find_grippers(lambda: HostLoop(), "LO")


# ----------------------------------------------------------------------------- CLI


def test_cli_object_sets_scene_before_data_overrides(monkeypatch, tmp_path):
    from soijax import cli
    from soijax import data as dataset

    seen = {}

    def fake_generate(cfg, out, progress=True, overwrite=False, devices=0):
        seen["cfg"] = cfg
        return out

    monkeypatch.setattr(dataset, "generate", fake_generate)
    assert (
        cli.main(
            [
                "--quiet",
                "generate",
                str(tmp_path / "d"),
                "--object",
                "collar",
                "--data.loop.mass",
                "0.03",
                "--data.bounds.eps",
                "0.01",
            ]
        )
        == 0
    )
    cfg, collar = seen["cfg"], preset("collar")
    assert cfg.loop == LoopParams(**{**collar.loop.__dict__, "mass": 0.03})
    assert cfg.sim == collar.sim and cfg.bounds == Bounds(**{**collar.bounds.__dict__, "eps": 0.01})
    assert cli.main(["--quiet", "generate", str(tmp_path / "e")]) == 0
    assert seen["cfg"].loop == LoopParams() and seen["cfg"].bounds == Bounds()
    assert cli.main(["--quiet", "generate", str(tmp_path / "f"), "--object", "sock"]) == 2
