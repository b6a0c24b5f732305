"""Pictures of a joint path in a scene, drawn by MuJoCo's offscreen renderer: an animated GIF or a PNG strip.

`render_path(robot, scene, path, out_file)` builds the robot + scene model (`gadget_jax.scene.scene_model`) and
writes, by the suffix of ``out_file``:

* ``.gif``: the path played at the arm's speed, time-parameterised within its joint velocity and
  acceleration limits (`gadget_jax.sim.timing`, as `make video` does) and sampled at ``fps`` frames per second;
* ``.png``: a strip of ``num_poses`` states at evenly spaced waypoints, start on the left, each labelled.

Frames show the arm's visual geoms, its collision spheres (translucent, the geometry the planner keeps
clear) and the obstacles; the TCP path is drawn as a line of small green spheres. The parts are public for
scripts that render other states (`make video` renders the states executed in physics):
`render_frames(m, robot, states, ...)` draws RGB frames of any robot + scene model (`scene_model`,
`execution_model`), `frame_states` samples a timed path at a frame rate, `tcp_positions` and `path_camera`
give the trace and the default view, `write_gif` and `write_strip` write the files.

MuJoCo picks its OpenGL back end when `mujoco` is first imported, from ``MUJOCO_GL``: ``egl`` (a GPU, or
Mesa's EGL on a CPU), ``osmesa`` (software, CPU; ``apt-get install libosmesa6``) or ``glfw`` (a display). Set
it before Python starts; when no back end can start the renderer, `RenderError` says so. GIFs and PNGs are
written with Pillow (no ffmpeg), via a temporary file and a rename.
"""

from __future__ import annotations

import dataclasses
import numbers
import os
import pathlib

import mujoco
import numpy as np

from gadget_jax.errors import ConfigurationError, RenderError, SceneError
from gadget_jax.robot.arm import COLLISION_GROUP, Robot, load_robot, validate_configs
from gadget_jax.scene.mjcf import scene_model
from gadget_jax.scene.primitives import Scene
from gadget_jax.sim.execution import joint_qpos_addresses
from gadget_jax.sim.timing import joint_limits, time_parameterise

FORMATS = (".gif", ".png")
MAX_MARKERS = 60  # TCP trace spheres per frame (a long trace is thinned evenly)
MARKER_RADIUS = 0.008  # m
MARKER_RGBA = (0.1, 0.8, 0.1, 1.0)
GL_HELP = ("MuJoCo's offscreen renderer needs an OpenGL back end, chosen by MUJOCO_GL before mujoco is first "
           "imported: MUJOCO_GL=egl (a GPU, or Mesa's EGL: libegl1), MUJOCO_GL=osmesa (software rendering on a CPU: "
           "apt-get install libosmesa6; PYOPENGL_PLATFORM unset or osmesa) or MUJOCO_GL=glfw (a display)")


@dataclasses.dataclass(frozen=True)
class RenderCamera:
    """A free camera (MuJoCo's `MjvCamera`): it looks at `lookat` (3,) m from `distance` m, turned `azimuth`
    deg about the world z axis and tilted `elevation` deg (negative: from above)."""

    lookat: tuple[float, float, float] = (0.3, 0.0, 0.4)
    distance: float = 2.0
    azimuth: float = 35.0
    elevation: float = -30.0


def path_camera(tcp_path) -> RenderCamera:
    """The default view of a path (`make video`'s): from behind and above the base, 35 deg off the line from
    the base to the path's last TCP point, looking at a point half-way to it (a shelf opens towards the robot).

    Args:
        tcp_path: (K, 3) TCP positions along the path, m.
    """
    goal = np.asarray(tcp_path, np.float64)[-1]
    return RenderCamera(lookat=(0.5 * goal[0], 0.5 * goal[1], max(0.3, 0.5 * goal[2] + 0.2)), distance=2.0,
                        azimuth=float(np.degrees(np.arctan2(goal[1], goal[0]))) + 35.0, elevation=-30.0)


def frame_states(t: np.ndarray, q: np.ndarray, fps: float) -> np.ndarray:
    """The states of a timed path, (K,) s and (K, dof) rad, linearly resampled every 1 / `fps` s: (F, dof)."""
    times = np.arange(0.0, t[-1] + 1e-9, 1.0 / fps)
    return np.stack([np.interp(times, t, q[:, j]) for j in range(q.shape[1])], axis=1)


def tcp_positions(m: mujoco.MjModel, robot: Robot, states: np.ndarray) -> np.ndarray:
    """(K, 3) m: the TCP site's position at each of the (K, dof) states of a robot + scene model `m`."""
    qadr = joint_qpos_addresses(m, robot)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp")
    d = mujoco.MjData(m)
    out = []
    for q in np.asarray(states, np.float64):
        d.qpos[qadr] = q
        mujoco.mj_kinematics(m, d)
        out.append(d.site_xpos[site].copy())
    return np.asarray(out).reshape(-1, 3)


def render_frames(m: mujoco.MjModel, robot: Robot, states: np.ndarray, camera: RenderCamera, *,
                  size: tuple[int, int] = (400, 300), markers: np.ndarray | None = None) -> np.ndarray:
    """RGB frames of a robot + scene model at each state (module docstring).

    Args:
        m: the model: the robot's joints plus obstacles (`scene_model`, `execution_model`); its offscreen
            buffer (``<visual><global offwidth offheight>``, default 640 x 480) must hold `size`.
        robot: the arm (its joint names).
        states: (K, dof) rad.
        camera: the view.
        size: (width, height) pixels.
        markers: (N, 3) m, points drawn as small green spheres in every frame (at most `MAX_MARKERS` of them,
            evenly spaced), e.g. the TCP path; None for none.

    Returns:
        (K, height, width, 3) uint8.

    Raises:
        RenderError: a bad size, or MuJoCo's renderer cannot start (the message says which MUJOCO_GL to set).
    """
    width, height = check_size(size)
    if m.vis.global_.offwidth < width or m.vis.global_.offheight < height:
        raise RenderError(f"render_frames: size {width} x {height} exceeds the model's offscreen buffer "
                          f"{m.vis.global_.offwidth} x {m.vis.global_.offheight} (<visual><global offwidth offheight>)")
    qadr = joint_qpos_addresses(m, robot)
    points = np.zeros((0, 3)) if markers is None else np.asarray(markers, np.float64).reshape(-1, 3)
    points = points[:: max(1, -(-len(points) // MAX_MARKERS))]
    renderer = open_renderer(m, width, height)
    try:
        d = mujoco.MjData(m)
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:], cam.distance = camera.lookat, camera.distance
        cam.azimuth, cam.elevation = camera.azimuth, camera.elevation
        opt = mujoco.MjvOption()
        opt.geomgroup[COLLISION_GROUP] = 1
        frames = []
        for q in np.asarray(states, np.float64):
            d.qpos[qadr] = q
            mujoco.mj_kinematics(m, d)
            renderer.update_scene(d, camera=cam, scene_option=opt)
            _add_markers(renderer.scene, points)
            frames.append(renderer.render().copy())
    finally:
        renderer.close()
    return np.asarray(frames, np.uint8).reshape(-1, height, width, 3)


def open_renderer(m: mujoco.MjModel, width: int, height: int) -> mujoco.Renderer:
    """MuJoCo's offscreen renderer for `m`, or a `RenderError` that says why it cannot start and what to set."""
    try:
        return mujoco.Renderer(m, height, width)
    except Exception as e:  # noqa: BLE001 - FatalError, ImportError, RuntimeError, OpenGL errors: no GL context
        gl = os.environ.get("MUJOCO_GL")
        raise RenderError(f"MuJoCo's renderer cannot start with MUJOCO_GL={gl!r} ({type(e).__name__}: {e}). "
                          f"{GL_HELP}") from e


def _add_markers(scn: mujoco.MjvScene, points: np.ndarray) -> None:
    """Append small spheres at `points` (N, 3) to a scene already filled by `update_scene`."""
    for p in points:
        if scn.ngeom >= scn.maxgeom:
            return
        mujoco.mjv_initGeom(scn.geoms[scn.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE, np.array([MARKER_RADIUS, 0.0, 0.0]),
                            p, np.eye(3).reshape(-1), np.array(MARKER_RGBA, np.float32))
        scn.ngeom += 1


def write_gif(frames, path: str | os.PathLike, fps: float, colors: int = 128) -> pathlib.Path:
    """An animated GIF of (K, H, W, 3) uint8 frames at `fps`, looping, one adaptive palette of `colors` (2-256) per
    frame.

    Pillow merges a frame identical to the one before it into that one (adding up their durations).
    """
    from PIL import Image

    path = pathlib.Path(path)
    if not (isinstance(colors, int) and 2 <= colors <= 256):
        raise RenderError(f"write_gif: colors must be an int in 2..256, got {colors!r}")
    imgs = [Image.fromarray(np.asarray(f)).convert("P", palette=Image.Palette.ADAPTIVE, colors=colors) for f in frames]
    tmp = path.with_name(f".{path.stem}.tmp.gif")
    imgs[0].save(tmp, save_all=True, append_images=imgs[1:], duration=int(round(1000 / fps)), loop=0, optimize=True)
    tmp.replace(path)
    return path


def write_strip(frames, path: str | os.PathLike, labels: tuple[str, ...] = ()) -> pathlib.Path:
    """A PNG of (K, H, W, 3) uint8 frames side by side (4 px white gaps), frame i with ``labels[i]`` top left."""
    from PIL import Image, ImageDraw

    path = pathlib.Path(path)
    frames = np.asarray(frames, np.uint8)
    k, h, w, _ = frames.shape
    gap = 4
    strip = Image.new("RGB", (k * w + (k - 1) * gap, h), (255, 255, 255))
    draw = ImageDraw.Draw(strip)
    for i, f in enumerate(frames):
        strip.paste(Image.fromarray(f), (i * (w + gap), 0))
        if i < len(labels):  # black on a white box: legible on MuJoCo's black background and on the scene
            xy = (i * (w + gap) + 5, 4)
            left, top, right, bottom = draw.textbbox(xy, labels[i])
            draw.rectangle((left - 2, top - 2, right + 2, bottom + 2), fill=(255, 255, 255))
            draw.text(xy, labels[i], fill=(0, 0, 0))
    tmp = path.with_name(f".{path.stem}.tmp.png")
    strip.save(tmp, format="PNG")
    tmp.replace(path)
    return path


def check_size(size) -> tuple[int, int]:
    """(width, height) as positive ints, or a `RenderError`."""
    try:
        width, height = (int(s) for s in size)
    except (TypeError, ValueError) as e:
        raise RenderError(f"size must be (width, height) in pixels, got {size!r}") from e
    if width < 1 or height < 1 or (width, height) != tuple(size):
        raise RenderError(f"size must be (width, height), positive integers, got {size!r}")
    return width, height


def _check_inputs(robot: Robot, scene: Scene, path, out_file, size, fps, num_poses):
    """(the output path, the (T, dof) float64 path, (width, height)) of `render_path`'s arguments, or a typed error."""
    out = pathlib.Path(out_file)
    if out.suffix.lower() not in FORMATS:
        raise RenderError(f"render_path: unknown output format {out.suffix or '(no suffix)'!r} of {str(out)!r}; "
                          f"use one of {FORMATS}")
    if not isinstance(scene, Scene):
        raise SceneError(f"render_path: scene must be a gadget_jax Scene (gj.load_scene, gj.generate_scene), got "
                         f"{type(scene).__name__}")
    want = f"render_path: path must be (T, {robot.dof}) rad for {robot.name}, T >= 1"
    if path is None:
        raise ConfigurationError(f"{want}; got None (a failed plan has no path)")
    q = validate_configs(robot, path, what="render_path: path", check_limits=False).astype(np.float64)
    if q.ndim != 2 or len(q) < 1:
        raise ConfigurationError(f"{want}; got shape {q.shape}")
    if not (isinstance(fps, numbers.Real) and np.isfinite(fps) and fps > 0):
        raise RenderError(f"render_path: fps must be a positive number, got {fps!r}")
    if not (isinstance(num_poses, numbers.Integral) and num_poses >= 1):
        raise RenderError(f"render_path: num_poses must be an int >= 1, got {num_poses!r}")
    return out, q, check_size(size)


def render_path(robot: Robot | str, scene: Scene, path, out_file: str | os.PathLike, *, fps: float = 12.0,
                size: tuple[int, int] = (400, 300), camera: RenderCamera | None = None,
                num_poses: int = 5) -> pathlib.Path:
    """Render a joint path in a scene to a GIF or a PNG strip, chosen by `out_file`'s suffix (module docstring).

    Args:
        robot: the arm, or a name in `ROBOT_NAMES` (the GIF needs one of the four arms' limit tables).
        scene: the obstacles.
        path: (T, dof) rad, e.g. a `GadgetPlan`'s ``path`` (joint limits are not checked).
        out_file: ``*.gif`` (the path at the arm's speed, `fps` frames a second) or ``*.png`` (a strip of
            `num_poses` states); missing folders are made.
        fps: GIF frames per second.
        size: (width, height) of one frame, pixels.
        camera: the view; default `path_camera` of the path's TCP positions.
        num_poses: PNG states, at evenly spaced waypoints (fewer when the path has fewer waypoints).

    Returns:
        The path written.

    Raises:
        RenderError: an unknown suffix, a bad size, fps or num_poses, or no OpenGL back end for MuJoCo's renderer.
        ConfigurationError: a path that is not (T, dof) and finite, or (GIF) an arm without a limit table.
        SceneError: a scene that is not a `Scene`, or whose obstacle names clash with the robot's.
        RobotError: an unknown robot name.
    """
    robot = robot if isinstance(robot, Robot) else load_robot(robot)
    out, q, (width, height) = _check_inputs(robot, scene, path, out_file, size, fps, num_poses)
    m = scene_model(robot, scene)
    m.vis.global_.offwidth = max(int(m.vis.global_.offwidth), width)  # our own model: fit the buffer to the size
    m.vis.global_.offheight = max(int(m.vis.global_.offheight), height)
    tcp = tcp_positions(m, robot, q)
    camera = path_camera(tcp) if camera is None else camera
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".gif":
        states = q[:1]
        if len(q) > 1:
            traj = time_parameterise(q, *joint_limits(robot.name, robot.dof))
            states = frame_states(traj.t, traj.q, fps)
        return write_gif(render_frames(m, robot, states, camera, size=(width, height), markers=tcp), out, fps)
    idx = np.unique(np.linspace(0, len(q) - 1, num_poses).round().astype(int))
    frames = render_frames(m, robot, q[idx], camera, size=(width, height), markers=tcp)
    return write_strip(frames, out, tuple(f"waypoint {k}/{len(q) - 1}" for k in idx))
