"""A browser viewer of closed-loop episodes (viser), live or recorded.

``soijax view FILE`` opens a recorded episode; ``soijax demo --view`` and ``soijax evaluate
--view`` stream the episode they run into the same viewer, step by step. The page is served
by `viser <https://viser.studio>`_ (three.js in the browser, a websocket to this process): it
shows the loop, the target, the grippers and their bounds, the planner's predicted rollout
and the distance over time, with play/pause, a step slider, a speed slider and a switch per
layer, as MuJoCo's viewer does for a simulation.

The episode it shows and its file are :mod:`soijax.tasks.recording`'s (re-exported here).

Scene nodes
-----------
Stable names (tests and scripts find them with ``viewer.server.scene.get_handle_by_name``):
``/loop/particles`` (the simulator's particles, the rim's red), ``/loop/observed`` (the
planner's input, orange), ``/target`` (green), ``/target_grippers/0`` and ``/1`` (where the
target holds the grippers), ``/grippers/0`` and ``/1`` (frames at the gripper poses, each with
a box ``/grippers/i/body``), ``/bounds/step/0`` and ``/1`` (spheres of radius ε: no action moves a
gripper outside its sphere), ``/bounds/distance`` (the rails, centred between the grippers,
on which each gripper keeps ``d_lb ≤ ‖R0 − R1‖ ≤ d_ub``: green while it holds, red if not),
``/plan/rollout`` (the predicted particles over the horizon, light to dark, of the plan made at
the step shown; at the last step, the last plan: :func:`plan_index`), ``/plan/grippers`` (the
planned gripper paths) and ``/grid``.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path
from typing import Optional

import numpy as np

from soijax.constraints import Bounds
from soijax.tasks.recording import (  # the episode the viewer shows, importable from here too
    ARRAYS,
    FORMAT,
    VERSION,
    Episode,
    Recorder,
    check_episode,
    load_episode,
    plan_predictor,
    save_episode,
)

NODES = (
    "/loop/particles",
    "/loop/observed",
    "/target",
    "/target_grippers/0",
    "/target_grippers/1",
    "/grippers/0",
    "/grippers/1",
    "/grippers/0/body",
    "/grippers/1/body",
    "/bounds/step/0",
    "/bounds/step/1",
    "/bounds/distance",
    "/plan/rollout",
    "/plan/grippers",
    "/grid",
)
LAYERS = {  # GUI switch -> the nodes it shows
    "simulator particles": ("/loop/particles",),
    "observed particles": ("/loop/observed",),
    "target": ("/target", "/target_grippers/0", "/target_grippers/1"),
    "grippers": ("/grippers/0", "/grippers/1"),
    "bounds": ("/bounds/step/0", "/bounds/step/1", "/bounds/distance"),
    "planned rollout": ("/plan/rollout", "/plan/grippers"),
}
# the simulator's materials (soijax.sim.scene): rim red, handles blue
RED, ORANGE, GREEN, BLUE, GREY = (230, 38, 25), (255, 160, 40), (40, 170, 60), (40, 80, 240), (70, 70, 70)
STEPS_PER_SECOND = 10  # simulated control rate (one action per 0.1 s)


# ----------------------------------------------------------------------------- the viewer


def _wxyz(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def _rails(grippers: np.ndarray, bounds: Bounds):
    """(2, 2, 3) segments where each gripper may sit, centred between them, and whether it holds."""
    r0, r1 = grippers[0, :3].astype(np.float64), grippers[1, :3].astype(np.float64)
    d = float(np.linalg.norm(r0 - r1))
    u = (r0 - r1) / d if d > 1e-9 else np.array([1.0, 0.0, 0.0])
    c = 0.5 * (r0 + r1)
    lo, hi = 0.5 * bounds.d_lb, 0.5 * bounds.d_ub
    seg = np.array([[c + lo * u, c + hi * u], [c - lo * u, c - hi * u]], np.float32)
    return seg, bounds.d_lb <= d <= bounds.d_ub


def _shade(color, t: int) -> np.ndarray:
    """(t, 3) uint8: ``color`` from light (first) to full (last)."""
    w = np.linspace(0.35, 1.0, max(t, 1))[:, None]
    return (255 - w * (255 - np.asarray(color, np.float64))).astype(np.uint8)


def plan_index(ep: Episode, k: int) -> int:
    """The plan shown at frame ``k``: the one made there, or at the last frame (no plan is made
    there) the last one, whose first predicted state is the prediction of that frame: what a
    live view, always at its newest frame, shows while the next solve runs."""
    return min(k, ep.steps - 1)


def has_display() -> bool:
    """Whether a browser can open a window here (a desktop, or an X/Wayland display)."""
    return sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


class Viewer:
    """A viser server showing one :class:`Episode`, recorded or growing step by step.

    ``show(episode)`` replaces what is shown (a live run calls it after every step with the
    episode so far; with "follow live" on, the last step is shown). ``frame`` is the step
    shown; ``play``, ``pause`` and ``set_frame`` are what the GUI's button and slider call.
    Port 0 picks a free port; a busy port is replaced by the next free one (viser's rule).

    ``server`` is the :class:`viser.ViserServer` (its scene holds :data:`NODES`); ``gui`` its
    controls by name: ``play`` (the Play/Pause button), ``step`` (the slider), ``speed`` (steps
    per second), ``loop``, ``follow`` ("follow live"), ``status`` (the readout), ``plot`` (the
    distance), and one switch per :data:`LAYERS` name.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8080, label: str = "soijax viewer"):
        import contextlib
        import io

        try:
            import viser
        except ImportError as e:  # an optional dependency: a library install may leave it out
            raise ImportError(
                "the viewer needs viser: pip install 'soijax[viewer]' (scripts/setup.sh installs it)"
            ) from e

        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner: we print our own URL line
            self.server = viser.ViserServer(host=host, port=port, label=label, verbose=False)
        self.host = host
        self.episode: Optional[Episode] = None
        self.frame = 0
        self.playing = False
        self._lock = threading.RLock()
        self._drawn = threading.Condition(self._lock)  # notified after every frame drawn
        self._stop = threading.Event()
        self._nodes = {}
        self.server.scene.set_up_direction("+z")
        self._gui()
        self._thread = threading.Thread(target=self._run, name="soijax-viewer-playback", daemon=True)
        self._thread.start()

    # -- public

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        host = "localhost" if self.host in ("", "0.0.0.0", "::") else self.host
        return f"http://{host}:{self.port}"

    def clients(self) -> int:
        """Browsers connected now (viser counts a page once it has rendered and sent its camera)."""
        return len(self.server.get_clients())

    def show(self, episode: Episode) -> None:
        """Show ``episode``; the first call also sets the camera and the static nodes."""
        ep = check_episode(episode)
        with self._lock:
            first = self.episode is None
            grew = self.episode is not None and ep.steps > self.episode.steps
            self.episode = ep
            self._scene(ep, first)
            g = self.gui
            g["step"].max = max(ep.steps, 1)
            g["step"].disabled = ep.steps == 0
            if g["follow"].value and (first or grew):
                self.frame = ep.steps
            self._draw(min(self.frame, ep.steps), force=True)

    def set_frame(self, k: int) -> None:
        """Show step ``k`` (clamped to the episode)."""
        with self._lock:
            if self.episode is not None:
                self._draw(int(np.clip(k, 0, self.episode.steps)))

    def wait_for_frame(self, k: int, timeout: Optional[float] = None) -> bool:
        """Block until frame ``k`` or a later one is shown (by playback, the GUI or a call);
        False if ``timeout`` seconds pass first. For scripts and tests that follow playback."""
        with self._drawn:
            return self._drawn.wait_for(lambda: self.frame >= k, timeout)

    def play(self) -> None:
        with self._lock:
            if self.episode is not None and self.frame >= self.episode.steps:
                self._draw(0)  # at the end: play from the start, as a video player does
            self.playing = True
            self._acc = 0.0
            self.gui["follow"].value = False
            self.gui["play"].label = "Pause"
            self.gui["play"].icon = self._icons.PLAYER_PAUSE

    def pause(self) -> None:
        with self._lock:
            self.playing = False
            self.gui["play"].label = "Play"
            self.gui["play"].icon = self._icons.PLAYER_PLAY

    def toggle(self) -> None:
        self.pause() if self.playing else self.play()

    def tick(self, seconds: float) -> None:
        """Advance playback by ``seconds`` of wall time at the speed slider's steps per second."""
        with self._lock:
            if not self.playing or self.episode is None:
                return
            self._acc += seconds * float(self.gui["speed"].value)
            while self._acc >= 1.0:
                self._acc -= 1.0
                if self.frame >= self.episode.steps:
                    if self.gui["loop"].value:
                        self._draw(0)
                    else:
                        self.pause()
                        return
                else:
                    self._draw(self.frame + 1)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        import contextlib
        import io

        with contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()

    # -- building

    def _gui(self) -> None:
        import viser

        gui = self.server.gui
        self._icons = viser.Icon
        self._acc = 0.0
        g = {}
        with gui.add_folder("Playback"):
            g["play"] = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            g["step"] = gui.add_slider("Step", min=0, max=1, step=1, initial_value=0, disabled=True)
            g["speed"] = gui.add_slider(
                "Steps per second",
                min=0.5,
                max=30.0,
                step=0.5,
                initial_value=5.0,
                hint=f"the simulation runs {STEPS_PER_SECOND} steps per second",
            )
            g["loop"] = gui.add_checkbox("Loop", initial_value=False)
            g["follow"] = gui.add_checkbox(
                "Follow live", initial_value=True, hint="show each new step of a running episode as it arrives"
            )
        g["status"] = gui.add_markdown("waiting for an episode")
        g["plot"] = gui.add_uplot(
            (np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1)),
            (
                {"label": "step"},
                {"label": "distance (cm)", "stroke": "rgb(230,38,25)", "width": 2},
                {"label": "threshold (cm)", "stroke": "rgb(120,120,120)", "dash": [5, 5], "width": 1},
                {
                    "label": "shown",
                    "stroke": "rgba(0,0,0,0)",
                    "points": {"show": True, "size": 8, "fill": "rgb(40,80,240)"},
                },
            ),
            title="distance to target",
            aspect=1.6,
            scales={"x": {"time": False, "auto": True}, "y": {"range": [0.0, 1.0]}},
        )
        with gui.add_folder("Layers"):
            for name in LAYERS:
                g[name] = gui.add_checkbox(name, initial_value=True)
                g[name].on_update(lambda _, name=name: self._layer(name))
        self.gui = g

        @g["play"].on_click
        def _(_):
            self.toggle()

        @g["step"].on_update
        def _(_):
            with self._lock:
                if self.episode is not None and int(g["step"].value) != self.frame:
                    g["follow"].value = False
                    self._draw(int(g["step"].value))

    def _scene(self, ep: Episode, first: bool) -> None:
        """Nodes whose data do not change from frame to frame; the others are created once."""
        sc, nd = self.server.scene, self._nodes
        if first:
            nd["/grid"] = sc.add_grid(
                "/grid", width=1.0, height=1.0, cell_size=0.05, section_size=0.25, position=(0.0, 0.0, 0.0)
            )
            nd["/loop/particles"] = self._points("/loop/particles", ep.particles[0], RED, 0.006)
            nd["/loop/observed"] = self._points("/loop/observed", ep.observed[0], ORANGE, 0.004)
            for i in range(2):
                nd[f"/grippers/{i}"] = sc.add_frame(f"/grippers/{i}", axes_length=0.04, axes_radius=0.0015)
                nd[f"/grippers/{i}/body"] = sc.add_box(f"/grippers/{i}/body", color=GREY, dimensions=(0.02,) * 3)
                nd[f"/bounds/step/{i}"] = sc.add_icosphere(
                    f"/bounds/step/{i}", radius=ep.bounds.eps, color=BLUE, opacity=0.12, subdivisions=2
                )
            nd["/bounds/distance"] = sc.add_line_segments(
                "/bounds/distance",
                np.zeros((2, 2, 3), np.float32),
                colors=GREEN,
                thickness=4.0,
                thickness_units="screen",
            )
            centre = ep.particles[0].mean(axis=0).astype(np.float64)
            self.server.initial_camera.look_at = tuple(centre)
            self.server.initial_camera.position = tuple(centre + np.array([0.3, -0.42, 0.3]))
        for i in range(2):
            nd[f"/bounds/step/{i}"].radius = ep.bounds.eps
        # the target and the plan's shapes may differ between episodes: made afresh
        nd["/target"] = self._points("/target", ep.target, GREEN, 0.006)
        tg = np.nan_to_num(ep.target_grippers)
        for i in range(2):
            nd[f"/target_grippers/{i}"] = sc.add_frame(
                f"/target_grippers/{i}",
                axes_length=0.03,
                axes_radius=0.001,
                position=tuple(tg[i, :3]),
                wxyz=tuple(_wxyz(tg[i, 3])),
                origin_color=GREEN,
            )
        t, m = ep.plan.shape[1:3] if ep.steps else (0, 0)
        if self._plan_shape != (t, m):
            self._plan_shape = (t, m)
            colors = np.repeat(_shade(BLUE, t), m, axis=0) if m else np.zeros((1, 3), np.uint8)
            nd["/plan/rollout"] = self._points("/plan/rollout", np.zeros((max(t * m, 1), 3), np.float32), colors, 0.005)
            segs = np.zeros((2 * max(t, 1), 2, 3), np.float32)
            nd["/plan/grippers"] = sc.add_line_segments(
                "/plan/grippers", segs, colors=BLUE, thickness=3.0, thickness_units="screen"
            )
        for name in LAYERS:
            self._layer(name)

    def _points(self, name: str, points, colors, size: float):
        # float32: the shown points are the episode's to the bit (float16 is viser's default)
        return self.server.scene.add_point_cloud(
            name,
            np.asarray(points, np.float32),
            colors=colors,
            point_size=size,
            point_shape="circle",
            point_shading="flat",
            precision="float32",
        )

    _plan_shape = None
    _yrange = None

    def _layer(self, name: str) -> None:
        with self._lock:
            on = bool(self.gui[name].value)
            for node in LAYERS[name]:
                if node in self._nodes:
                    self._nodes[node].visible = on and self._available(node)

    def _available(self, node: str) -> bool:
        """Whether ``node`` has something to show at the current frame."""
        ep = self.episode
        if ep is None:
            return False
        if node.startswith("/plan/"):
            return ep.steps > 0 and (node == "/plan/grippers" or ep.plan.shape[2] > 0)
        if node.startswith("/target_grippers/"):
            return bool(np.all(np.isfinite(ep.target_grippers)))
        return True

    # -- drawing

    def _draw(self, k: int, force: bool = False) -> None:
        """Show frame ``k`` of the episode (every node that changes with it, the GUI's readouts)."""
        ep, nd, g = self.episode, self._nodes, self.gui
        if k == self.frame and not force:
            return
        self.frame = k
        nd["/loop/particles"].points = ep.particles[k]
        nd["/loop/observed"].points = ep.observed[k]
        grips = ep.grippers[k]
        for i in range(2):
            nd[f"/grippers/{i}"].position = tuple(grips[i, :3].astype(np.float64))
            nd[f"/grippers/{i}"].wxyz = tuple(_wxyz(float(grips[i, 3])))
            nd[f"/bounds/step/{i}"].position = tuple(grips[i, :3].astype(np.float64))
        seg, holds = _rails(grips, ep.bounds)
        nd["/bounds/distance"].points = seg
        nd["/bounds/distance"].colors = np.broadcast_to(np.array(GREEN if holds else RED, np.uint8), (2, 2, 3)).copy()
        if ep.steps:
            j = plan_index(ep, k)
            t, m = ep.plan.shape[1:3]
            if m:
                nd["/plan/rollout"].points = ep.plan[j].reshape(t * m, 3)
            path = np.concatenate([ep.grippers[j][None, :, :3], ep.plan_grippers[j][:, :, :3]])  # (T+1, 2, 3)
            nd["/plan/grippers"].points = np.concatenate(
                [np.stack([path[:-1, i], path[1:, i]], axis=1) for i in range(2)]
            ).astype(np.float32)
        for name in ("grippers", "planned rollout", "target"):
            self._layer(name)
        if int(g["step"].value) != k:
            g["step"].value = k
        self._readout(ep, k)
        with self._drawn:
            self._drawn.notify_all()

    def _readout(self, ep: Episode, k: int) -> None:
        g = self.gui
        d = 100 * ep.distance
        head = f"**step {k} / {ep.steps}** (t = {k / STEPS_PER_SECOND:.1f} s)"
        head += f" — {ep.label}" if ep.label else ""
        lines = [
            head,
            f"distance to target: **{d[k]:.2f} cm** (start {d[0]:.2f} cm, threshold {100 * ep.threshold:.0f} cm)",
        ]
        if k < ep.steps:
            lines.append(f"solve {ep.solve_ms[k]:.0f} ms, plan cost {ep.plan_cost[k]:.4g}")
        gap = float(np.linalg.norm(ep.grippers[k, 0, :3] - ep.grippers[k, 1, :3]))
        lines.append(
            f"gripper distance {100 * gap:.1f} cm (bounds {100 * ep.bounds.d_lb:.0f}–"
            f"{100 * ep.bounds.d_ub:.0f} cm), step bound ε {100 * ep.bounds.eps:.1f} cm"
        )
        g["status"].content = "  \n".join(lines)
        x = np.arange(ep.steps + 1, dtype=np.float64)
        shown = np.full(ep.steps + 1, np.nan)
        shown[k] = d[k]
        if self._yrange != (top := float(1.1 * max(d.max(), 100 * ep.threshold))):
            self._yrange = top
            g["plot"].scales = {"x": {"time": False, "auto": True}, "y": {"range": [0.0, top]}}
        g["plot"].data = (x, d.astype(np.float64), np.full(ep.steps + 1, 100 * ep.threshold), shown)

    def _run(self) -> None:
        last = time.perf_counter()
        while not self._stop.wait(1 / 30):
            now = time.perf_counter()
            self.tick(now - last)
            last = now


def serve(viewer: Viewer, seconds: Optional[float] = None, open_browser: bool = True, echo=print) -> None:
    """Keep ``viewer`` serving for ``seconds`` (None: until Ctrl-C), then stop it.

    The URL is printed; a browser is opened only where one can show a window.
    """
    echo(
        f"viewer: {viewer.url}  (from another machine: ssh -L {viewer.port}:localhost:{viewer.port} THIS_HOST, "
        f"then open http://localhost:{viewer.port})"
    )
    if open_browser and has_display():
        import webbrowser

        webbrowser.open(viewer.url)
    try:
        if seconds is None:
            echo("viewer: serving until Ctrl-C")
            while True:
                time.sleep(3600)
        else:
            time.sleep(max(0.0, seconds))
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()


def view(
    path,
    host: str = "127.0.0.1",
    port: int = 8080,
    seconds: Optional[float] = None,
    open_browser: bool = True,
    echo=print,
) -> None:
    """``soijax view FILE``: serve a recorded episode (checked before the server starts)."""
    ep = load_episode(path)
    viewer = Viewer(host, port, label=f"soijax: {Path(path).name}")
    viewer.gui["follow"].value = False
    viewer.show(ep)
    viewer.set_frame(0)
    echo(
        f"{path}: {ep.steps} steps, {ep.target.shape[0]} particles, distance {100 * ep.distance[0]:.2f} cm → "
        f"{100 * ep.distance[-1]:.2f} cm"
    )
    serve(viewer, seconds, open_browser, echo)


__all__ = [
    "ARRAYS",
    "Episode",
    "FORMAT",
    "LAYERS",
    "NODES",
    "Recorder",
    "VERSION",
    "Viewer",
    "check_episode",
    "has_display",
    "load_episode",
    "plan_index",
    "plan_predictor",
    "save_episode",
    "serve",
    "view",
]
