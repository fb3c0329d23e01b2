"""Physics that varies: the ranges an episode draws its loop from, and the datasets made with them."""

import argparse
import dataclasses
import json
import math
import os
import shutil

import numpy as np
import pytest

from soijax.config import add_options, from_options
from soijax.data import GenerateConfig, generate, load_dataset
from soijax.data import format as fmt
from soijax.scene import FACTOR_FIELDS, LoopParams, PhysicsRanges, SceneSpec
from soijax.sim.host import HostLoop
from soijax.sim.objects import FABRIC_RANGES, ON_TABLE, PRESETS

TABLE = ON_TABLE["bag-table"]


def _config(scene: SceneSpec, **run) -> GenerateConfig:
    return GenerateConfig.in_scene(scene, **run)


# ----------------------------------------------------------------------------- the ranges


def test_ranges_validate_and_read_back():
    for bad in ((0.0, 1.0), (2.0, 1.0), (1.0,), (1.0, math.inf), (-1.0, 1.0), "ab"):
        with pytest.raises(ValueError, match=r"PhysicsRanges.mass must be a \(low, high\) pair"):
            PhysicsRanges(mass=bad)
    assert not PhysicsRanges().varied and PhysicsRanges(table_below=(1.0, 1.1)).varied
    scene = TABLE.scene(32, FABRIC_RANGES)
    assert SceneSpec.from_dict(json.loads(json.dumps(scene.to_dict()))) == scene  # lists back to tuples
    old = scene.to_dict()
    del old["physics"]  # a record written before the ranges existed: fixed physics
    assert SceneSpec.from_dict(old).physics == PhysicsRanges() and not SceneSpec.from_dict(old).physics.varied
    cfg = _config(scene)
    assert cfg.scene == scene and GenerateConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_ranges_from_the_command_line():
    parser = argparse.ArgumentParser()
    add_options(parser, "data", GenerateConfig())
    args = parser.parse_args(["--data.physics.bend_stiffness", "0.7,1.4", "--data.physics.mass", "0.8,1.25"])
    cfg = from_options(args, "data", GenerateConfig())
    assert cfg.physics == PhysicsRanges(bend_stiffness=(0.7, 1.4), mass=(0.8, 1.25))
    bad = parser.parse_args(["--data.physics.table_friction", "1.3,0.7"])
    with pytest.raises(ValueError, match=r"PhysicsRanges.table_friction .* \(from --data.physics.table_friction"):
        from_options(bad, "data", GenerateConfig())


def test_the_table_objects_vary_the_presets_stay_fixed_and_either_carries_ranges_when_asked():
    for p in PRESETS.values():
        assert p.physics == PhysicsRanges() and not p.scene().physics.varied, p.name
    for p in ON_TABLE.values():
        assert p.physics == FABRIC_RANGES and p.scene(16).physics == FABRIC_RANGES, p.name
        assert p.scene(16, PhysicsRanges()).physics == PhysicsRanges()  # fixed when asked
    for p in (*PRESETS.values(), *ON_TABLE.values()):
        assert p.scene(16, FABRIC_RANGES).physics == FABRIC_RANGES and p.scene(16, FABRIC_RANGES).loop == p.loop
    assert all(lo < 1 < hi for lo, hi in (getattr(FABRIC_RANGES, k) for k in FACTOR_FIELDS))


def _generate_object(out, obj: str, *extra: str):
    from soijax import cli

    argv = ["--quiet", "generate", str(out), "--object", obj, "--data.n_episodes", "3", "--data.actions_per_episode"]
    argv += ["1", "--data.batch_size", "3", "--data.n_particles", "16", "--data.backend", "mujoco", *extra]
    assert cli.main(argv) == 0
    return load_dataset(str(out))


def test_generate_object_draws_the_presets_physics(tmp_path):
    """`soijax generate --object` on a table object: each episode its own physics, inside the
    preset's ranges, recorded in the scene; --fixed-physics and the contact-free presets keep
    the preset's values in every episode."""
    p = ON_TABLE["hem-table"]
    ds = _generate_object(tmp_path / "table", p.name)
    assert ds.scene.physics == FABRIC_RANGES and ds.scene.sim == p.sim and ds.scene.loop == p.loop
    factors = ds.physics / fmt.physics_row(p.loop)
    assert len({tuple(row) for row in ds.physics}) == 3 and np.all(np.ptp(factors, axis=0) > 0)  # every field varies
    lo, hi = (np.array([getattr(FABRIC_RANGES, k)[j] for k in FACTOR_FIELDS]) for j in (0, 1))
    assert np.all(factors >= lo * (1 - 1e-12)) and np.all(factors <= hi * (1 + 1e-12))
    np.testing.assert_array_equal(ds.physics, np.stack([fmt.physics_row(ds.config.episode_loop(i)) for i in range(3)]))
    fixed = _generate_object(tmp_path / "fixed", p.name, "--fixed-physics")
    assert not fixed.scene.physics.varied
    np.testing.assert_array_equal(fixed.physics, np.tile(fmt.physics_row(p.loop), (3, 1)))
    assert np.abs(fixed.particles[:, 0] - ds.particles[:, 0]).max() > 1e-3  # another physics, another rest shape
    bag = _generate_object(tmp_path / "bag", "bag")
    assert not bag.scene.physics.varied and bag.scene == PRESETS["bag"].scene(16)
    np.testing.assert_array_equal(bag.physics, np.tile(fmt.physics_row(PRESETS["bag"].loop), (3, 1)))


def _factors(loops, base: LoopParams) -> np.ndarray:
    return np.array([[getattr(x, k) / getattr(base, k) for k in FACTOR_FIELDS] for x in loops])


def test_draws_are_log_uniform_in_the_range_and_held_out_outside_it():
    base, r, n = TABLE.loop, FABRIC_RANGES, 4000
    rng = np.random.default_rng(0)
    lo, hi = (np.log([getattr(r, k)[j] for k in FACTOR_FIELDS]) for j in (0, 1))
    train = np.log(_factors([r.draw(base, rng) for _ in range(n)], base))
    assert np.all(train >= lo - 1e-12) and np.all(train <= hi + 1e-12)
    # log-uniform: the mean of the log factor is the middle of the log range, within 5 standard errors
    np.testing.assert_array_less(np.abs(train.mean(0) - (lo + hi) / 2), 5 * (hi - lo) / math.sqrt(12 * n))
    held = np.log(_factors([r.draw(base, rng, held_out=True) for _ in range(n)], base))
    w = hi - lo
    above, below = held >= hi - 1e-12, held <= lo + 1e-12
    assert np.all(above | below) and np.all(held <= hi + w + 1e-12) and np.all(held >= lo - w - 1e-12)
    np.testing.assert_array_less(np.abs(above.mean(0) - 0.5), 5 * 0.5 / math.sqrt(n))  # either side, equal odds
    # a fixed field stays the preset's; the other fields' draws do not depend on which ones vary
    only = PhysicsRanges(bend_stiffness=r.bend_stiffness)
    a, b = only.draw(base, np.random.default_rng(3)), r.draw(base, np.random.default_rng(3))
    assert a.bend_stiffness == b.bend_stiffness and dataclasses.replace(a, bend_stiffness=base.bend_stiffness) == base
    assert only.draw(base, np.random.default_rng(3), held_out=True).mass == base.mass
    assert PhysicsRanges().draw(base, rng) == base
    # the table stays below the handles, and a loop without a table keeps none
    high = PhysicsRanges(table_below=(100.0, 100.0)).draw(base, rng)
    assert high.table_below == pytest.approx(0.99 * base.height) and high.table_height > 0
    assert r.draw(LoopParams(), rng).table_below == 0.0


# ----------------------------------------------------------------------------- datasets

RUN = dict(n_episodes=3, actions_per_episode=3, n_particles=32, seed=5, batch_size=2, frames_per_action=2)


@pytest.fixture(scope="module")
def table_sets(tmp_path_factory):
    """C MuJoCo datasets of the bag on a table: every range of FABRIC_RANGES, and fixed."""
    root = tmp_path_factory.mktemp("physics")
    out = {}
    for name, ranges in (("varied", FABRIC_RANGES), ("fixed", PhysicsRanges())):
        cfg = _config(TABLE.scene(32, ranges), backend="mujoco", **RUN)
        generate(cfg, str(root / name), progress=False)
        out[name] = load_dataset(str(root / name))
    return root, out


def test_recorded_physics_is_what_was_simulated(table_sets):
    root, sets = table_sets
    ds, fixed = sets["varied"], sets["fixed"]
    cfg = ds.config
    assert ds.meta["version"] == fmt.FORMAT_VERSION == 3 and ds.meta["physics_fields"] == list(fmt.PHYSICS_FIELDS)
    assert fmt.PHYSICS_FIELDS == FACTOR_FIELDS and ds.physics.shape == (3, 6) and ds.physics.dtype == np.float64
    expect = np.stack([fmt.physics_row(cfg.episode_loop(i)) for i in range(3)])  # the (seed, episode) stream
    np.testing.assert_array_equal(ds.physics, expect)
    assert len({tuple(row) for row in ds.physics}) == 3 and np.all(ds.physics[:, 2] > 0)  # friction kept on
    np.testing.assert_array_equal(fixed.physics, np.tile(fmt.physics_row(TABLE.loop), (3, 1)))
    np.testing.assert_array_equal(ds.actions, fixed.actions)  # the policy's stream is the physics-free one
    # replaying the recorded actions from the recorded start in the recorded loop gives every recorded frame
    fpa = ds.frames_per_action
    for e in range(ds.n_episodes):
        for loop, same in ((ds.episode_loop(e), True), (TABLE.loop, False)):
            host = HostLoop(loop, cfg.sim)
            host.set_state(ds.state[e, 0])
            states = [host.state() for a in ds.actions[e] for _ in host.step_frames(a, fpa)]
            if same:
                np.testing.assert_array_equal(np.stack(states), ds.state[e, 1:])
            else:  # the preset's own physics is another path: the test can fail
                assert np.abs(np.stack(states)[:, :70] - ds.state[e, 1:, :70]).max() > 1e-3
    # the same episodes in another batch size: the stream is the episode's, not the chunk's
    other = str(root / "varied_b3")
    generate(dataclasses.replace(cfg, batch_size=3), other, progress=False)
    for k, v in ds.arrays().items():
        np.testing.assert_array_equal(load_dataset(other).arrays()[k], v, err_msg=k)


def test_a_version2_dataset_reads_in_the_scenes_physics(table_sets, tmp_path):
    _, sets = table_sets
    src = sets["varied"]
    d = tmp_path / "v2"
    shutil.copytree(src.path, d)
    meta = json.loads((d / "meta.json").read_text())
    meta["version"] = 2
    del meta["physics_fields"], meta["arrays"]["physics"], meta["config"]["physics"], meta["scene"]["physics"]
    (d / "meta.json").write_text(json.dumps(meta))
    for name in os.listdir(d):
        if name.endswith(".npz"):
            with np.load(d / name) as z:
                arrays = {k: z[k] for k in z.files if k != "physics"}
            np.savez(d / name, **arrays)
    old = load_dataset(str(d))
    np.testing.assert_array_equal(old.physics, np.tile(fmt.physics_row(TABLE.loop), (3, 1)))
    assert old.episode_loop(2) == TABLE.loop and not old.config.physics.varied
    np.testing.assert_array_equal(old.particles, src.particles)


def test_a_stiffer_episode_sags_less(tmp_path):
    """Only the bending stiffness drawn: at rest (frame 0), the higher it is, the less the loop hangs."""
    cfg = GenerateConfig(
        n_episodes=6, actions_per_episode=1, n_particles=32, seed=1, batch_size=6, backend="mujoco",
        physics=PhysicsRanges(bend_stiffness=(0.5, 2.0)),
    )  # fmt: skip
    generate(cfg, str(tmp_path / "stiff"), progress=False)
    ds = load_dataset(str(tmp_path / "stiff"))
    k = ds.physics[:, 0]
    np.testing.assert_array_equal(ds.physics[:, 1:], np.tile(fmt.physics_row(cfg.loop)[1:], (6, 1)))
    assert k.max() / k.min() > 1.5
    sag = cfg.loop.height - ds.particles[:, 0, :, 2].min(axis=1)
    order = np.argsort(k)
    assert np.all(np.diff(sag[order]) < 0), (k[order], sag[order])
    assert np.ptp(sag) > 0.01  # centimetres apart, not rounding


def test_values_that_change_no_model_take_the_fixed_path(tmp_path):
    """The table's friction varied on a loop with no table: episodes built one by one, the same arrays."""
    base = GenerateConfig(backend="mujoco", **RUN)
    varied = dataclasses.replace(base, physics=PhysicsRanges(table_friction=(0.5, 2.0)))
    generate(base, str(tmp_path / "a"), progress=False)
    generate(varied, str(tmp_path / "b"), progress=False)
    a, b = load_dataset(str(tmp_path / "a")), load_dataset(str(tmp_path / "b"))
    assert len(set(b.physics[:, 4])) == 3
    for k, v in a.arrays().items():
        if k != "physics":
            np.testing.assert_array_equal(b.arrays()[k], v, err_msg=k)


def test_mjx_matches_c_mujoco_on_varied_physics(tmp_path):
    """The contact-free bag with stiffness, damping and mass drawn per episode: MJX's per-episode
    model values against C MuJoCo, within test_data's MJX-vs-C bounds (float32 against float64)."""
    ranges = PhysicsRanges(bend_stiffness=(0.5, 2.0), damping=(0.7, 1.4), mass=(0.8, 1.25))
    cfg = GenerateConfig(
        n_episodes=3, actions_per_episode=4, n_particles=32, seed=7, batch_size=2, backend="mjx",
        frames_per_action=2, physics=ranges,
    )  # fmt: skip
    paths = {k: str(tmp_path / k) for k in ("mjx", "mjx_b3", "host", "host_fixed")}
    generate(cfg, paths["mjx"], progress=False)
    generate(dataclasses.replace(cfg, batch_size=3), paths["mjx_b3"], progress=False)  # the same compiled function
    generate(dataclasses.replace(cfg, backend="mujoco"), paths["host"], progress=False)
    generate(dataclasses.replace(cfg, backend="mujoco", physics=PhysicsRanges()), paths["host_fixed"], progress=False)
    m, host, fixed = (load_dataset(paths[k]) for k in ("mjx", "host", "host_fixed"))
    np.testing.assert_array_equal(m.physics, host.physics)
    np.testing.assert_allclose(host.actions, m.actions, atol=1e-6)
    np.testing.assert_allclose(host.grippers, m.grippers, atol=1e-5)
    np.testing.assert_allclose(host.particles, m.particles, atol=1e-3)
    np.testing.assert_allclose(host.state, m.state, atol=5e-2)
    np.testing.assert_allclose(host.state[..., :70], m.state[..., :70], atol=1e-3)
    # the bound is tight enough to tell the episodes' physics from the preset's
    assert np.abs(fixed.particles - m.particles).max() > 1e-2
    for k, v in m.arrays().items():
        np.testing.assert_array_equal(load_dataset(paths["mjx_b3"]).arrays()[k], v, err_msg=k)
