"""The on-a-table objects remember their path (soijax.tasks.memory), in C MuJoCo and MJX alike.

Measured (benchmarks/RESULTS.md, Path memory; 64 draws): bag-table 1.36 cm median two-path
distance, 0.046 cm with its bending friction and table switched off, 0.019 cm for the bag
preset; closing gaps <= 0.1 mm. MJX (float32) drifts from C MuJoCo (float64) by up to
1.2 mm over 33 actions, as much as C MuJoCo drifts from itself when its state is rounded to
float32 after every action (1.2 mm): stick and slip make the scene sensitive to rounding.
"""

import dataclasses

import mujoco
import numpy as np
import pytest

from soijax.sim.objects import ON_TABLE, PRESETS, preset
from soijax.sim.scene import compile_model
from soijax.tasks.memory import path_memory, random_pose, without_memory
from soijax.tasks.trials import move_actions


@pytest.fixture(scope="module")
def bag_memory():
    return path_memory("bag-table", draws=16, seed=0)


def test_the_bag_on_a_table_remembers_its_path(bag_memory):
    assert bag_memory.median >= 0.01, f"median two-path distance {bag_memory.median * 100:.3f} cm"
    assert bag_memory.gaps.max() < 1e-3  # the loop stays closed while it sticks and drags


def test_without_friction_and_table_the_shape_is_a_function_of_the_poses(bag_memory):
    off = path_memory(without_memory(preset("bag-table")), draws=16, seed=0)
    assert off.median < 0.001, f"median {off.median * 100:.3f} cm with the new terms off"
    assert off.median < bag_memory.median / 10
    assert path_memory("bag", draws=4, seed=0).median < 0.001  # the shipped objects are as they were


def test_each_object_has_its_table_variant_and_the_presets_are_contact_free():
    assert set(ON_TABLE) == {f"{name}-table" for name in PRESETS}
    for name, p in PRESETS.items():
        t = ON_TABLE[f"{name}-table"]
        assert p.loop.bend_friction == 0 and p.loop.table_below == 0 and p.loop.table_height is None
        assert t.loop.bend_friction > 0 and 0 < t.loop.table_below < t.loop.height
        assert t.loop.n_links == p.loop.n_links and t.loop.radius == p.loop.radius
        assert t.bounds == p.bounds  # the same object, the same workspace


def test_only_the_loop_and_the_table_collide():
    p = preset("bag-table")
    model, layout = compile_model(p.loop, p.sim)
    table = [i for i in range(model.ngeom) if model.geom(i).name == "table"]
    assert len(table) == 1 and model.geom_pos[table[0], 2] == pytest.approx(p.loop.table_height)
    touching = [i for i in range(model.ngeom) if model.geom_contype[i] or model.geom_conaffinity[i]]
    spheres = [i for i in touching if i not in table]
    assert len(spheres) == p.loop.n_links and all(model.geom_conaffinity[i] == 0 for i in spheres)
    # contact points, not extra weight: each link weighs its share of the loop, as without a table
    np.testing.assert_allclose(model.body_mass[layout.link_body], p.loop.mass / p.loop.n_links, rtol=1e-9)
    free = compile_model(preset("bag").loop, preset("bag").sim)[0]
    assert free.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT  # without a table: no contact at all
    assert not model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT


def test_bad_memory_values_fail_with_the_field_name():
    loop = preset("bag-table").loop
    with pytest.raises(ValueError, match="bend_friction"):
        dataclasses.replace(loop, bend_friction=-0.1)
    with pytest.raises(ValueError, match="table_below"):
        dataclasses.replace(loop, table_below=loop.height)


@pytest.mark.slow
def test_mjx_drifts_from_c_mujoco_no_more_than_rounding_does():
    """Same start, 33 actions: MJX against C MuJoCo, beside C MuJoCo against itself with its
    state rounded to float32 after every action (the rounding MJX's float32 state has)."""
    from soijax.sim.plant import make_plant

    p = preset("bag-table")
    ref, rounded, mjx = (make_plant(b, p.loop, p.sim) for b in ("mujoco", "mujoco", "mjx"))
    rng = np.random.default_rng(0)
    rest = ref.gripper_pose()
    g1 = random_pose(rng, p.bounds, rest, 0.15, 1.0)
    g2 = random_pose(rng, p.bounds, rest, 0.15, 1.0)
    actions = np.concatenate([move_actions(rest, g1, p.bounds, 2), move_actions(g1, g2, p.bounds, 2)])
    e_mjx, e_round = [], []
    for a in actions:
        for plant in (ref, rounded, mjx):
            plant.step(a)
        rounded.set_state(rounded.state().astype(np.float32).astype(np.float64))
        e_mjx.append(np.abs(mjx.particles() - ref.particles()).max())
        e_round.append(np.abs(rounded.particles() - ref.particles()).max())
    assert max(e_mjx) < 2 * max(e_round) + 0.5e-3, (max(e_mjx), max(e_round))
    assert np.abs(ref.particles()[:, 2] - p.loop.table_height).min() < 2 * p.loop.capsule_radius  # it touched


def test_the_hem_on_a_table_stays_closed_at_its_1ms_step():
    """Episode 370 of the fixed-physics hem-table dataset (seed 0), the worst of its 600 at the 2 ms
    step: the stiff band pulled nearly taut and dragged opens the closing connects 1.39 mm; at the
    preset's 1 ms step (closing time constant 0.002 s) 0.57 mm. The other objects keep 2 ms."""
    from soijax.data import GenerateConfig
    from soijax.data.host import generate_batch_host
    from soijax.scene import PhysicsRanges, SimParams

    p = preset("hem-table")
    half = dict(timestep=0.001, move_steps=50, settle_steps=50, closing_solref=0.002)
    assert p.sim == dataclasses.replace(SimParams(), iterations=20, **half)
    assert p.sim.action_period == pytest.approx(SimParams().action_period)  # the same 0.1 s action
    assert all(
        ON_TABLE[n].sim == dataclasses.replace(SimParams(), iterations=20) for n in ("bag-table", "collar-table")
    )
    two_ms = dataclasses.replace(p.sim, timestep=0.002, move_steps=25, settle_steps=25, closing_solref=0.004)
    gaps = {}
    for name, sim in (("1 ms", p.sim), ("2 ms", two_ms)):
        cfg = GenerateConfig.in_scene(
            p.scene(16, PhysicsRanges()), sim=sim, actions_per_episode=20, frames_per_action=6, seed=0
        )
        gaps[name] = float(generate_batch_host(cfg, np.array([370]))["residual"].max())
    assert gaps["2 ms"] > 1.2e-3 and gaps["1 ms"] < 0.7e-3, gaps


@pytest.mark.slow
def test_random_policy_episodes_stay_finite_and_closed(tmp_path):
    """The data policy's random actions on each object on a table, each episode in its own physics
    (FABRIC_RANGES). Measured at full size with fixed physics (the first 600-episode datasets,
    12,000 actions an object): no NaN; largest closing gap 0.38 mm on bag-table, 0.51 mm on
    collar-table (0.55 mm on the bag); hem-table's was 1.39 mm at the 2 ms step (23 of 72,600
    frames above 1 mm), which its 1 ms step brought down to 0.57 mm on the worst episodes."""
    from soijax.data import GenerateConfig, generate, load_dataset

    for name in ON_TABLE:
        scene = preset(name).scene(16)
        cfg = GenerateConfig.in_scene(
            scene,
            n_episodes=2,
            actions_per_episode=20,
            batch_size=2,
            backend="mujoco",
            seed=1,
        )
        ds = load_dataset(generate(cfg, str(tmp_path / name), progress=False))
        particles, _, _ = ds.action_frames()
        assert np.isfinite(np.asarray(particles)).all()
        assert ds.scene.physics.varied and len({tuple(row) for row in ds.physics}) == 2
        assert np.asarray(ds.residual).max() < 1e-3, name
