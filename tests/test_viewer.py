"""The browser viewer (:mod:`soijax.viewer`): the episode file, the recorder, the viser scene,
playback, and a real headless Chromium that loads the page and draws the loop.

The recorded episodes are checked against what produced them (the closed loop's own log,
``soijax evaluate``'s JSONL record) and the recorded plan rollout against the planner's own
cost of that plan; the page against its pixels.
"""

import io
import json
import os
import shutil
import time
import zipfile
from types import SimpleNamespace
from typing import NamedTuple

import jax
import numpy as np
import pytest

from soijax import cli, costs
from soijax import viewer as V
from soijax.constraints import Bounds
from soijax.costs import CostConfig
from soijax.fileio import UnsupportedVersion
from soijax.models import GNN, ModelConfig, save_model
from soijax.models.gnn import init_params
from soijax.planning import PlannerConfig
from soijax.scene import SceneSpec
from soijax.sim.objects import preset

S, N, T = 5, 32, 3
# the small model and planner of tests/test_evaluate.py: the same compiled solve (persistent cache)
N_MODEL = 16
PLANNER = PlannerConfig(horizon=2, samples=8, refine=1, lbfgs_steps=1, linesearch="none")
COST = CostConfig(sinkhorn_iterations=5)


def _ring(r: float, z: float, n: int = N) -> np.ndarray:
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([r * np.cos(th), 0.8 * r * np.sin(th), np.full(n, z)], axis=1).astype(np.float32)


def synthetic(steps: int = S, m: int = N) -> V.Episode:
    """A loop shrinking towards a smaller target ring, the grippers following; plan = the next rings."""
    radius = 0.12 - 0.006 * np.arange(steps + T + 1)
    parts = np.stack([_ring(radius[k], 0.3) for k in range(steps + 1)])
    grips = np.zeros((steps + 1, 2, 4), np.float32)
    grips[:, 0, 0], grips[:, 1, 0], grips[:, :, 2] = radius[: steps + 1], -radius[: steps + 1], 0.3
    grips[:, 0, 3] = 0.05 * np.arange(steps + 1)
    plan = np.stack([np.stack([_ring(radius[k + t + 1], 0.3, m) for t in range(T)]) for k in range(steps)])
    plan_grips = np.stack([np.stack([grips[min(k + t + 1, steps)] for t in range(T)]) for k in range(steps)])
    target = _ring(0.08, 0.3)
    dist = np.array([costs.hybrid_metric(p, target) for p in parts])
    actions = np.diff(grips.reshape(steps + 1, 8), axis=0)
    return V.Episode(
        parts,
        parts + 0.002,
        grips,
        target,
        grips[-1],
        actions,
        plan.reshape(steps, T, m, 3),
        plan_grips,
        dist,
        np.full(steps, 12.5),
        np.linspace(1.0, 0.1, steps),
        Bounds(),
        0.05,
        "synthetic",
    )


def _arrays_equal(a: V.Episode, b: V.Episode) -> None:
    for k in V.ARRAYS:
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)


# ----------------------------------------------------------------------------- the file


def test_episode_round_trip_is_exact_and_plain_numpy(tmp_path):
    ep = V.check_episode(synthetic())
    path = V.save_episode(tmp_path / "e.episode.npz", ep)
    back = V.load_episode(path)
    _arrays_equal(ep, back)
    assert back.bounds == Bounds() and back.threshold == 0.05 and back.label == "synthetic" and back.steps == S
    with np.load(path) as z:  # anyone with numpy reads it
        assert json.loads(str(z["meta"]))["format"] == "soijax-episode"
        assert z["plan"].shape == (S, T, N, 3) and z["particles"].dtype == np.float32
    assert [p.name for p in tmp_path.iterdir()] == ["e.episode.npz"]  # no temporary file left


def test_a_controller_without_a_model_records_no_predicted_points(tmp_path):
    ep = synthetic(m=0)
    back = V.load_episode(V.save_episode(tmp_path / "vs.npz", ep))
    assert back.plan.shape == (S, T, 0, 3)


def _one_line_error(exc, path, *words):
    msg = str(exc.value)
    assert "\n" not in msg and str(path) in msg, msg
    for w in words:
        assert w in msg, msg


def test_load_refuses_missing_foreign_truncated_and_damaged_files(tmp_path):
    good = V.save_episode(tmp_path / "good.npz", synthetic())
    with pytest.raises(FileNotFoundError) as e:
        V.load_episode(tmp_path / "nope.npz")
    _one_line_error(e, tmp_path / "nope.npz", "no episode file", "soijax demo")

    cut = tmp_path / "cut.npz"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ValueError) as e:
        V.load_episode(cut)
    _one_line_error(e, cut, "truncated or corrupted")

    text = tmp_path / "text.npz"
    text.write_text("not an archive\n")
    with pytest.raises(ValueError) as e:
        V.load_episode(text)
    _one_line_error(e, text, "not a readable episode file")

    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, particles=np.zeros((3, 4, 3)))
    with pytest.raises(ValueError) as e:
        V.load_episode(foreign)
    _one_line_error(e, foreign, "not a soijax episode")

    single = tmp_path / "single.npy"
    np.save(single, np.zeros(3))
    with pytest.raises(ValueError) as e:
        V.load_episode(single)
    _one_line_error(e, single, "single NumPy array")

    def rewrite(name, **change):
        """``good`` with some members replaced (meta as a dict)."""
        with np.load(good) as z:
            data = {k: z[k] for k in z.files}
        meta = json.loads(str(data["meta"]))
        meta.update(change.pop("meta", {}))
        data.update(change, meta=np.array(json.dumps(meta)))
        path = tmp_path / name
        np.savez(path, **data)
        return path

    newer = rewrite("newer.npz", meta={"version": 2})
    with pytest.raises(UnsupportedVersion) as e:
        V.load_episode(newer)
    _one_line_error(e, newer, "version 2", "upgrade soijax")

    shape = rewrite("shape.npz", plan=np.zeros((S + 1, T, N, 3), np.float32))
    with pytest.raises(ValueError) as e:
        V.load_episode(shape)
    _one_line_error(e, shape, "plan has shape")

    nan = rewrite("nan.npz", particles=np.full((S + 1, N, 3), np.nan, np.float32))
    with pytest.raises(ValueError) as e:
        V.load_episode(nan)
    _one_line_error(e, nan, "particles holds NaN")

    bad = tmp_path / "missing.npz"
    with zipfile.ZipFile(good) as zin, zipfile.ZipFile(bad, "w") as zout:
        for item in zin.namelist():
            if item != "plan.npy":
                zout.writestr(item, zin.read(item))
    with pytest.raises(ValueError) as e:
        V.load_episode(bad)
    _one_line_error(e, bad, "['plan']", "missing")


def test_cli_view_reports_a_bad_file_in_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"\x00" * 10)
    assert cli.main(["view", str(bad), "--no-browser", "--seconds", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("soijax view: error: ") and "\n" not in err and "bad.npz" in err


def test_cli_view_serves_for_the_given_seconds(tmp_path, capsys, monkeypatch):
    path = V.save_episode(tmp_path / "e.npz", synthetic())
    slept, closed, real_close = [], [], V.Viewer.close

    def sleep(seconds):  # the viewer module's sleep: recorded; serving on past the given seconds is Ctrl-C
        slept.append(seconds)
        if len(slept) > 1 or seconds > 1:
            raise KeyboardInterrupt
        time.sleep(seconds)

    monkeypatch.setattr(V, "time", SimpleNamespace(**{**vars(time), "sleep": sleep}))
    monkeypatch.setattr(V.Viewer, "close", lambda self: (closed.append(self), real_close(self))[-1])
    assert cli.main(["view", str(path), "--port", "0", "--no-browser", "--seconds", "0.5"]) == 0
    assert slept == [0.5] and len(closed) == 1  # served the given seconds, once, then stopped
    out = capsys.readouterr().out
    assert f"{S} steps" in out and "viewer: http://127.0.0.1:" in out and "ssh -L" in out


# ----------------------------------------------------------------------------- the recorder


class _FakePlan(NamedTuple):  # what the recorder reads of a PlanResult (a pytree, as that is)
    actions: np.ndarray
    grippers: np.ndarray
    cost: float


def test_recorder_rebuilds_the_episode_from_its_steps():
    """StepViews cut from a known episode give that episode back (and each partial one on the way)."""
    from soijax.control import StepView

    ep = V.check_episode(synthetic())
    shown = []
    predict = lambda state, actions: ep.plan[int(state)]  # noqa: E731  (the step index stands for the state)
    rec = V.Recorder(ep.target, ep.bounds, ep.threshold, predict, ep.target_grippers, "synthetic", shown.append)
    rec.begin(ep.particles[0], ep.grippers[0], ep.observed[0])
    for k in range(S):
        plan = _FakePlan(
            np.concatenate([ep.actions[k : k + 1], np.zeros((T - 1, 8))]), ep.plan_grippers[k], ep.plan_cost[k]
        )
        rec(
            StepView(
                k,
                ep.particles[k],
                ep.observed[k],
                ep.grippers[k],
                k,
                plan,
                ep.solve_ms[k],
                ep.particles[k + 1],
                ep.observed[k + 1],
                ep.grippers[k + 1],
                ep.target,
            )
        )
    assert [e.steps for e in shown] == list(range(S + 1))
    _arrays_equal(rec.episode(), ep)
    np.testing.assert_allclose(rec.episode().distance, ep.distance, rtol=1e-6)  # the recorder's own metric
    with pytest.raises(ValueError, match="step 2 after 5 steps"):
        rec(StepView(2, *([None] * 10)))


class _FakeBatch:
    """A plant batch whose particles and grippers move by each scene's action: known frames, no physics."""

    def __init__(self, b: int):
        self.b = b

    def set_states(self, states):
        self.offset = np.asarray(states, np.float64)[:, :3].copy()
        self.grips = np.zeros((self.b, 2, 4))

    def step(self, actions):
        a = np.asarray(actions, np.float64).reshape(self.b, 2, 4)
        self.grips += a
        self.offset += a[:, 0, :3]

    def particles(self, n):
        return (_ring(0.1, 0.3, n)[None] + self.offset[:, None]).astype(np.float32)

    def gripper_pose(self):
        return self.grips.copy()

    def closing_residual(self):
        return np.zeros((self.b, 2))


class _FakeController:
    """Plans ``T`` copies of a step that depends on the scene (its target's first coordinate)."""

    history, horizon = 1, T

    def initial_memory(self):
        return jax.numpy.zeros((T, 8))

    def _plan(self, target):
        a = jax.numpy.zeros((T, 8)).at[:, 0].set(0.001 + target[0, 0])
        return _FakePlan(a, jax.numpy.zeros((T, 2, 4)) + target[0, 0], jax.numpy.sum(a))

    def act(self, obs, target, key, memory):
        return self._plan(target), memory

    def act_batch(self, obs, targets, keys, memory):
        plans = [self._plan(t) for t in targets]
        return _FakePlan(*(jax.numpy.stack(x) for x in zip(*[(p.actions, p.grippers, p.cost) for p in plans]))), memory


@pytest.mark.parametrize("solver", ["batch", "each"])
def test_evaluate_chunks_hand_their_first_trial_to_the_recorder(solver):
    """run_episodes' ``on_step`` sees scene 0 of the chunk, step by step, as the chunk's own arrays hold it."""
    from types import SimpleNamespace

    from soijax.control.runner import run_episodes

    b, steps = 2, 3
    chunk = [
        SimpleNamespace(start_state=np.full(5, 0.01 * (i + 1)), target_particles=_ring(0.08, 0.3) + 0.01 * i, key=i)
        for i in range(b)
    ]
    views = []
    res = run_episodes(
        _FakeController(),
        _FakeBatch(b),
        np.stack([t.target_particles for t in chunk]),
        [t.key for t in chunk],
        steps,
        N,
        starts=np.stack([t.start_state for t in chunk]),
        solver=solver,
        on_step=views.append,
    )
    parts, grips, acts, solve_ms = res.particles, res.grippers, res.actions, res.solve_ms
    assert [v.index for v in views] == list(range(steps))
    for k, v in enumerate(views):
        np.testing.assert_array_equal(v.particles, parts[0, k])
        np.testing.assert_array_equal(v.observed, parts[0, k])
        np.testing.assert_array_equal(v.next_particles, parts[0, k + 1])
        np.testing.assert_array_equal(v.grippers, grips[0, k])
        np.testing.assert_array_equal(v.next_grippers, grips[0, k + 1])
        np.testing.assert_array_equal(np.asarray(v.state.current), parts[0, k])
        np.testing.assert_allclose(np.asarray(v.result.actions)[0], acts[0, k])  # scene 0's plan, not scene 1's
        assert np.asarray(v.result.actions).shape == (T, 8) and v.solve_ms == solve_ms[k]
        np.testing.assert_array_equal(v.target, chunk[0].target_particles)
    assert not np.allclose(acts[0], acts[1])


# ----------------------------------------------------------------------------- the viewer, server side


@pytest.fixture(scope="module")
def viewer():
    v = V.Viewer(port=0)
    yield v
    v.close()


def _points(v, name):
    return np.asarray(v.server.scene.get_handle_by_name(name).points)


def test_scene_holds_every_documented_node(viewer):
    ep = V.check_episode(synthetic())
    viewer.show(ep)
    for name in V.NODES:
        assert viewer.server.scene.get_handle_by_name(name) is not None, name
    # a fresh live view follows the last step, where no plan is made: it shows the last plan
    assert viewer.frame == S
    np.testing.assert_array_equal(_points(viewer, "/loop/particles"), ep.particles[S])
    assert viewer.server.scene.get_handle_by_name("/plan/rollout").visible
    np.testing.assert_array_equal(_points(viewer, "/plan/rollout"), ep.plan[S - 1].reshape(T * N, 3))
    viewer.set_frame(2)
    np.testing.assert_array_equal(_points(viewer, "/loop/particles"), ep.particles[2])
    np.testing.assert_array_equal(_points(viewer, "/loop/observed"), ep.observed[2])
    np.testing.assert_array_equal(_points(viewer, "/target"), ep.target)
    np.testing.assert_array_equal(_points(viewer, "/plan/rollout"), ep.plan[2].reshape(T * N, 3))
    assert viewer.server.scene.get_handle_by_name("/plan/rollout").visible
    g = viewer.server.scene.get_handle_by_name("/grippers/0")
    np.testing.assert_allclose(g.position, ep.grippers[2, 0, :3], atol=1e-6)
    yaw = 2 * np.arctan2(g.wxyz[3], g.wxyz[0])
    np.testing.assert_allclose(yaw, ep.grippers[2, 0, 3], atol=1e-6)
    np.testing.assert_allclose(
        viewer.server.scene.get_handle_by_name("/bounds/step/1").position, ep.grippers[2, 1, :3], atol=1e-6
    )
    # the rails: from d_lb/2 to d_ub/2 either side of the grippers' midpoint, green while the distance holds
    rails = _points(viewer, "/bounds/distance")
    mid = ep.grippers[2, :, :3].mean(axis=0)
    np.testing.assert_allclose(np.linalg.norm(rails - mid, axis=-1), [[0.06, 0.18]] * 2, atol=1e-6)
    assert tuple(np.asarray(viewer.server.scene.get_handle_by_name("/bounds/distance").colors)[0, 0]) == V.GREEN
    # the planned gripper paths start at the grippers and pass through the plan's poses
    path = _points(viewer, "/plan/grippers")
    assert path.shape == (2 * T, 2, 3)
    np.testing.assert_allclose(path[0, 0], ep.grippers[2, 0, :3], atol=1e-6)
    np.testing.assert_allclose(path[T - 1, 1], ep.plan_grippers[2, T - 1, 0, :3], atol=1e-6)
    assert "step 2 / 5" in viewer.gui["status"].content


def test_layer_switches_hide_and_show_their_nodes(viewer):
    viewer.show(synthetic())
    viewer.set_frame(1)
    target = viewer.server.scene.get_handle_by_name("/target")
    plan = viewer.server.scene.get_handle_by_name("/plan/rollout")
    assert target.visible and plan.visible
    viewer.gui["target"].value = False
    viewer.gui["planned rollout"].value = False
    assert not target.visible and not plan.visible
    viewer.set_frame(2)  # moving on does not bring them back
    assert not viewer.server.scene.get_handle_by_name("/target").visible
    viewer.gui["target"].value = True
    viewer.gui["planned rollout"].value = True
    assert viewer.server.scene.get_handle_by_name("/target").visible and plan.visible


def test_play_pause_and_the_slider_change_the_shown_frame(viewer):
    ep = V.check_episode(synthetic())
    viewer.show(ep)
    viewer.gui["step"].value = 1  # what a drag of the slider does
    assert viewer.frame == 1 and not viewer.gui["follow"].value
    np.testing.assert_array_equal(_points(viewer, "/loop/particles"), ep.particles[1])
    viewer.gui["speed"].value = 4.0
    viewer.pause()
    viewer.tick(10.0)
    assert viewer.frame == 1  # paused: time passes, the frame stays
    with viewer._lock:  # the playback thread ticks too: hold it off while stepping by hand
        viewer.play()
        assert viewer.playing and viewer.gui["play"].label == "Pause"
        viewer.tick(0.5)  # 4 steps per second for half a second
        assert viewer.frame == 3 and viewer.gui["step"].value == 3
        np.testing.assert_array_equal(_points(viewer, "/loop/particles"), ep.particles[3])
        viewer.tick(10.0)  # runs to the end and stops there
        assert viewer.frame == S and not viewer.playing and viewer.gui["play"].label == "Play"
    viewer.play()  # at the end, play starts over, and the playback thread advances it
    reached = viewer.wait_for_frame(2, timeout=120)  # the timeout: a hang guard only
    viewer.pause()
    assert reached and viewer.frame >= 2


def test_a_growing_episode_is_followed_live(viewer):
    ep = V.check_episode(synthetic())
    viewer.gui["follow"].value = True
    rec = V.Recorder(ep.target, on_update=viewer.show)
    rec.begin(ep.particles[0], ep.grippers[0])
    assert viewer.frame == 0 and viewer.episode.steps == 0 and viewer.gui["step"].disabled
    viewer.show(
        ep._replace(
            **{k: getattr(ep, k)[:3] for k in ("particles", "observed", "grippers", "distance")},
            **{k: getattr(ep, k)[:2] for k in ("actions", "plan", "plan_grippers", "solve_ms", "plan_cost")},
        )
    )
    assert viewer.frame == 2 and viewer.gui["step"].max == 2
    viewer.show(ep)
    assert viewer.frame == S


# ----------------------------------------------------------------------------- a real browser


def _chromium():
    for name in (os.environ.get("SOIJAX_CHROMIUM", ""), "chromium", "chromium-browser", "google-chrome"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


# what makes three.js draw without a GPU: Chromium's software GL (SwiftShader through ANGLE)
CHROMIUM_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]


def _red_pixels(png: bytes) -> tuple:
    from PIL import Image

    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    red = (a[..., 0] > 170) & (a[..., 1] < 100) & (a[..., 2] < 100)  # the particles' colour, V.RED
    return int(red.sum()), float(a.reshape(-1, 3).std(axis=0).max()), len(np.unique(a.reshape(-1, 3), axis=0))


def test_headless_chromium_loads_the_page_and_draws_the_loop(tmp_path):
    exe = _chromium()
    if exe is None:
        pytest.skip("no Chromium on this machine (scripts/setup.sh installs Debian's chromium package)")
    sync_api = pytest.importorskip(
        "playwright.sync_api", reason="playwright is in the test extra: pip install -e '.[test]'"
    )
    ep = synthetic()
    v = V.Viewer(port=0)
    v.gui["follow"].value = False
    v.show(ep)
    v.set_frame(0)
    v.gui["speed"].value = 10.0
    try:
        with sync_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=exe, headless=True, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 640, "height": 480})
            console = []
            page.on("console", lambda m: console.append(m.text))
            page.goto(v.url)
            # generous: SwiftShader compiles each new shader on the CPU (12-35 s for the first frames on
            # two loaded cores, measured), then a screenshot takes a fraction of a second
            deadline = time.time() + 180
            while v.clients() == 0 and time.time() < deadline:  # viser counts a client once it has rendered
                time.sleep(0.1)
            assert v.clients() == 1, f"the page never connected; its console: {console[-5:]}"
            assert page.locator("canvas").count() >= 1

            def settled(previous=None):
                """A screenshot once two in a row agree (the first frames are drawn piecemeal, shader by
                shader), and differ from ``previous``'s red count when given (a change is on its way)."""
                last = None
                while True:
                    png = page.screenshot(timeout=180_000)
                    now = _red_pixels(png)
                    if (
                        now == last and now[0] > 0 and (previous is None or now[0] != previous)
                    ) or time.time() > deadline:
                        return png, now
                    last = now
                    time.sleep(0.3)

            png, (red, spread, colours) = settled()
            (tmp_path / "viewer.png").write_bytes(png)
            assert spread > 10 and colours > 50, "the screenshot is blank (one colour)"
            # red is also on the frames' x axes and the distance plot: the particles are the red that
            # goes when their layer is switched off
            v.gui["simulator particles"].value = False
            _, (red_off, _, _) = settled(previous=red)
            v.gui["simulator particles"].value = True
            assert red - red_off > 50, (
                f"{red} red pixels with the particles, {red_off} without: they are not drawn; "
                f"see {tmp_path / 'viewer.png'}"
            )
            # the page's Play button plays the episode on the server
            page.get_by_role("button", name="Play").click(force=True, timeout=10_000)
            while v.frame == 0 and time.time() < deadline:
                time.sleep(0.05)
            assert v.frame > 0
            browser.close()
    finally:
        v.close()


# ----------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    """tests/test_evaluate.py's untrained bag model: its solve is the one that suite compiled."""
    p = preset("bag")
    mcfg = ModelConfig(hidden=16, propagation_steps=1)
    # one jitted init (op by op, flax's init is hundreds of small uncached compiles)
    params = jax.jit(lambda key: init_params(mcfg, key, N_MODEL))(jax.random.PRNGKey(0))
    scene = SceneSpec(loop=p.loop, sim=p.sim, bounds=p.bounds, n_particles=N_MODEL, object="bag")
    return save_model(
        tmp_path_factory.mktemp("viewer") / "bag.msgpack", GNN(mcfg, N_MODEL), params, scene=scene, cost=COST
    )


def _plan_cost_of_rollout(plan: np.ndarray, target: np.ndarray) -> float:
    """The planner's objective of a predicted rollout (T, n, 3): Σ_t hybrid(x_t, x*)."""
    return float(sum(costs.hybrid(jax.numpy.asarray(x), jax.numpy.asarray(target), COST) for x in plan))


def test_demo_records_its_episode(tiny_model, tmp_path):
    from soijax.tasks.servoing import DemoConfig, episode_path, run_demo

    cfg = DemoConfig(checkpoint=str(tiny_model), steps=2, target_steps=2, out=str(tmp_path / "d.png"), planner=PLANNER)
    res = run_demo(cfg, progress=False, echo=lambda *a: None)
    assert res.episode == episode_path(cfg.out) == tmp_path / "d.episode.npz"
    ep = V.load_episode(res.episode)
    log = res.log
    for k in ("particles", "observed", "grippers", "actions", "plan_cost"):
        np.testing.assert_allclose(getattr(ep, k), getattr(log, k), rtol=1e-6, atol=1e-7, err_msg=k)
    np.testing.assert_allclose(ep.distance, log.distance, rtol=1e-5)
    np.testing.assert_allclose(ep.solve_ms, log.solve_ms, rtol=0.5)  # timed apart, around the same solve
    assert ep.plan.shape == (2, PLANNER.horizon, N_MODEL, 3) and np.all(np.isfinite(ep.target_grippers))
    assert ep.bounds == preset("bag").bounds and ep.threshold == cfg.threshold
    # the recorded rollout is the one the planner scored: its cost is the plan's cost
    for k in range(ep.steps):
        assert _plan_cost_of_rollout(ep.plan[k], ep.target) == pytest.approx(float(ep.plan_cost[k]), rel=1e-4)


def test_evaluate_streams_its_first_trial(tiny_model, tmp_path):
    from soijax.tasks import evaluation as E

    cfg = E.EvaluateConfig(
        task="servo:LO-SO",
        object="bag",
        trials=2,
        steps=2,
        model=str(tiny_model),
        out=str(tmp_path / "e.jsonl"),
        batch=2,
        backend="mujoco",
        planner=PLANNER,
        solver="each",
    )
    seen = []
    result = E.evaluate(cfg, progress=False, echo=lambda *a: None, on_episode=seen.append)
    assert [e.steps for e in seen] == [0, 1, 2]  # the start, then each step
    ep, rec = seen[-1], result.records[0]
    assert "trial 0" in ep.label
    np.testing.assert_allclose(100 * ep.distance, rec["distance_cm"], atol=1e-3)
    np.testing.assert_allclose(ep.actions, rec["actions"], atol=1e-8)
    np.testing.assert_allclose(ep.particles[-1], rec["final"], atol=1e-5)
    np.testing.assert_allclose(ep.target, rec["target"], atol=1e-5)
    for k in range(ep.steps):
        assert _plan_cost_of_rollout(ep.plan[k], ep.target) == pytest.approx(float(ep.plan_cost[k]), rel=1e-4)
