"""`soijax perceive`: GPS / LPS on a rendered scene or on saved RGB-D frames, and the frames file.

References: the simulator's particles from a plant built here (not the command's), and the
saved-frames path against the rendered-scene path on the same views. Images are 320×240
to keep rendering quick.
"""

import contextlib
import io

import numpy as np
import pytest

from soijax import cli
from soijax.costs import hybrid_metric
from soijax.perception import PerceptionError, load_frames, save_frames
from soijax.sim import cameras as C
from soijax.sim.host import HostLoop
from soijax.sim.objects import preset
from soijax.tasks.servoing import squeeze_and_turn

SMALL = ["--cameras.width", "320", "--cameras.height", "240"]


def _run(argv):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = cli.main(["--quiet"] + argv)
    return rc, out.getvalue()


def _number(text, before, after=" cm"):
    return float(text.split(before)[1].split(after)[0])


def _truth(obj, actions=0):
    p = preset(obj)
    plant = HostLoop(p.loop, p.sim)
    for a in squeeze_and_turn(actions):
        plant.step(a)
    return plant.particles(64), plant.gripper_pose()


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("perceive")
    paths = {k: d / f for k, f in (("frames", "bag.npz"), ("out", "bag.npy"), ("figure", "bag.png"))}
    rc, out = _run(
        [
            "perceive",
            "--scene",
            "bag",
            "--save-frames",
            str(paths["frames"]),
            "--out",
            str(paths["out"]),
            "--figure",
            str(paths["figure"]),
        ]
        + SMALL
    )
    assert rc == 0, out
    return paths, out, d


def test_a_rendered_scene_gives_particles_near_the_simulators(scene):
    paths, out, _ = scene
    particles = np.load(paths["out"])
    assert particles.shape == (64, 3) and particles.dtype == np.float32 and np.all(np.isfinite(particles))
    assert "GPS on the bag's scene at rest, 4 rendered views (320×240)" in out and "64 particles" in out
    truth, _ = _truth("bag")
    printed = _number(out, "particles: hybrid ")
    assert printed == pytest.approx(100 * hybrid_metric(particles, truth), abs=0.006)
    # the perceived particles lie on the tube's surface, 6 mm from the centre line: about 1 cm
    assert 0.3 < printed < 2.0
    assert paths["figure"].read_bytes()[:4] == b"\x89PNG" and paths["figure"].stat().st_size > 10_000


def test_saved_frames_hold_the_rig_the_grippers_and_the_simulators_particles(scene):
    paths, _, _ = scene
    views, extras = load_frames(paths["frames"])
    rig = C.camera_rig(C.CameraConfig(width=320, height=240))
    assert len(views) == len(rig) == 4
    for (rgb, depth, K, T), cam in zip(views, rig):
        assert rgb.shape == (240, 320, 3) and rgb.dtype == np.uint8 and depth.shape == (240, 320)
        np.testing.assert_allclose(K, cam.K)
        np.testing.assert_allclose(T, cam.T_world_cam)
        assert 0.5 < np.median(depth[depth > 0]) < 1.5  # metres: the rig stands ~0.94 m from the loop
    truth, grippers = _truth("bag")
    np.testing.assert_allclose(extras["particles"], truth, atol=1e-9)
    np.testing.assert_allclose(extras["grippers"], grippers, atol=1e-9)


def test_perceiving_saved_frames_gives_the_rendered_scenes_particles(scene):
    paths, _, d = scene
    rc, out = _run(["perceive", str(paths["frames"]), "--out", str(d / "again.npy"), "--figure", ""])
    assert rc == 0, out
    np.testing.assert_array_equal(np.load(d / "again.npy"), np.load(paths["out"]))  # same views, same seed
    assert "hybrid" in out and not (d / "perceived.png").exists()
    rc, out = _run(
        [
            "perceive",
            str(paths["frames"]),
            "--method",
            "lps",
            "--out",
            str(d / "lps.npy"),
            "--figure",
            str(d / "lps.png"),
            "--perception.n_particles",
            "48",
        ]
    )
    assert rc == 0, out
    lps = np.load(d / "lps.npy")
    assert lps.shape == (48, 3) and "LPS on" in out
    # 48 particles against the reference's 64: no exact EMD, the Chamfer distance alone
    assert "error against the 64 reference particles: CD" in out


def test_an_npz_out_is_an_observation_for_plan(scene, tmp_path, capsys):
    paths, _, _ = scene
    rc, out = _run(["perceive", str(paths["frames"]), "--out", str(tmp_path / "obs.npz"), "--figure", ""])
    assert rc == 0, out
    obs = np.load(tmp_path / "obs.npz")
    np.testing.assert_array_equal(obs["particles"], np.load(paths["out"]))
    np.testing.assert_allclose(obs["grippers"], load_frames(paths["frames"])[1]["grippers"], atol=1e-6)
    # frames without grippers cannot make an observation: refused before perceiving
    views, _ = load_frames(paths["frames"])
    bare = save_frames(tmp_path / "bare.npz", views)
    assert cli.main(["perceive", str(bare), "--out", str(tmp_path / "o.npz")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "holds no grippers; write the particles alone (--out NAME.npy)" in err


def test_a_scene_after_scripted_actions(tmp_path):
    frames = tmp_path / "moved.npz"
    rc, out = _run(
        [
            "perceive",
            "--scene",
            "hem",
            "--actions",
            "3",
            "--no-noise",
            "--method",
            "lps",
            "--save-frames",
            str(frames),
            "--out",
            str(tmp_path / "p.npy"),
            "--figure",
            "",
        ]
        + SMALL
    )
    assert rc == 0, out
    assert "the hem's scene after 3 scripted actions" in out
    truth, grippers = _truth("hem", actions=3)
    _, extras = load_frames(frames)
    np.testing.assert_allclose(extras["particles"], truth, atol=1e-9)
    rest, _ = _truth("hem")
    assert hybrid_metric(truth, rest) > 0.005  # the actions moved the loop: not the rest scene again
    assert 100 * hybrid_metric(np.load(tmp_path / "p.npy"), truth) < 3.0


def test_load_frames_refuses_bad_arrays(scene, tmp_path):
    paths, _, _ = scene
    views, extras = load_frames(paths["frames"])
    # a round trip through save_frames keeps everything (Frame objects or 4-tuples alike)
    frames = [C.Frame(*v) for v in views]
    again = save_frames(tmp_path / "again.npz", frames, extras["grippers"], extras["particles"])
    views2, extras2 = load_frames(again)
    for a, b in zip(views, views2):
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
    with pytest.raises(FileNotFoundError, match="no frames file at"):
        load_frames(tmp_path / "missing.npz")
    rgb = np.stack([v[0] for v in views])
    depth = np.stack([v[1] for v in views])
    K, T = np.stack([v[2] for v in views]), np.stack([v[3] for v in views])
    bad = [
        (dict(rgb=rgb, depth=depth[:2], K=K, T_world_cam=T), "want rgb (V, H, W, 3) and depth (V, H, W)"),
        (dict(rgb=rgb, depth=depth, K=K[:3], T_world_cam=T), "4 views but K"),
        (dict(rgb=rgb, depth=depth, K=K, T_world_cam=T * 2), "is not a rotation"),
        (dict(rgb=rgb, depth=np.zeros_like(depth), K=K, T_world_cam=T), "none of the 4 views has any valid depth"),
        (dict(rgb=rgb, depth=depth, K=K, T_world_cam=T, grippers=np.zeros((2, 3))), "grippers must be a (2, 4)"),
        (
            dict(rgb=rgb, depth=depth, K=K, T_world_cam=T, particles=np.full((5, 3), np.nan)),
            "particles holds NaN or infinite",
        ),
    ]
    for arrays, fragment in bad:
        path = tmp_path / "bad.npz"
        np.savez(path, **arrays)
        with pytest.raises(PerceptionError) as e:
            load_frames(path)
        assert fragment in str(e.value) and str(path) in str(e.value), str(e.value)
    assert issubclass(PerceptionError, ValueError)  # so the command prints it as one line, exit 2
