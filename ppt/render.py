"""Videos of throws with MuJoCo's own renderer, headless: ``python -m ppt.render RUN_FOLDER``, or
``python -m ppt.render --arm PITCH YAW SPEED`` for the arm's swing that gives a launch (``arm_clip``).

A run's clip shows its trained policy's last throw of a few evaluation episodes on each of a few
unseen planes (``ppt.learn.evaluation.evaluation_tasks``: the planes and targets the run was scored on). The
plane is its MuJoCo model with the free joint at the recorded position and quaternion, interpolated
to the frame rate; the target is a red ball on a pole, the path flown so far a line with its shadow
on the ground, and the camera looks from behind the throw, above and a little to its side, as
close as it can with the plane and the target both in the picture (``chase_camera``).

Offscreen OpenGL needs EGL or OSMesa: ``import ppt`` sets ``MUJOCO_GL`` to whichever is installed,
and without either a render raises ``RenderError`` with a one-line message while the rest of
ppt works. Clips are GIFs (Pillow), or MP4s where imageio-ffmpeg is installed.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import importlib.util
import os
import sys
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import ppt
from ppt import checkpoint
from ppt.checkpoint import checkpoints
from ppt.config import read_config
from ppt.host import build_fleets, practice_source, run_keys, stage
from ppt.learn import evaluation, learner, updates
from ppt.learn.config import ConfigError, TrainConfig
from ppt.sim import arm, arm_inverse
from ppt.sim.model import Fleet, build_fleet, build_spec
from ppt.sim.plane import base_design
from ppt.sim.throw import Flight, FlightConfig, throw

INSTALL = (
    "install EGL (Debian/Ubuntu: sudo apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri) "
    "or OSMesa (sudo apt-get install libosmesa6, then MUJOCO_GL=osmesa)"
)
TARGET_RGBA = (0.9, 0.05, 0.05, 1.0)
TRAIL_RGBA = (1.0, 0.75, 0.1, 1.0)
SHADOW_RGBA = (0.1, 0.1, 0.15, 0.5)
GEOMETRY = ("geom_size", "geom_pos", "geom_quat", "geom_rbound", "geom_aabb")  # what a design changes on screen
CLIP_NAME = "throws.gif"
ARM_CLIP_NAME = "arm_throw.gif"
FOVY = 45.0  # degrees, MuJoCo's default camera


class RenderError(RuntimeError):
    """No offscreen OpenGL (or no MP4 writer); the message is one line that says what to install."""


@dataclasses.dataclass(frozen=True)
class ClipConfig:
    """Frame size and rate, how long a landing stays on screen, and the camera's angles (degrees:
    azimuth from the throw's direction, elevation below the horizon)."""

    width: int = 320
    height: int = 240
    fps: float = 20.0
    hold: float = 0.5
    azimuth: float = 15.0
    elevation: float = -20.0

    def __post_init__(self):
        if not (16 <= self.width <= 4096 and 16 <= self.height <= 4096):
            raise ValueError(f"frame size must be 16 to 4096 pixels a side, got {self.width}x{self.height}")
        if not (1 <= self.fps <= 120 and self.hold >= 0):
            raise ValueError(f"fps must be in [1, 120] and hold >= 0, got {self.fps}, {self.hold}")


@dataclasses.dataclass(frozen=True)
class Shot:
    """One throw to film: design ``design`` of the fleet, its (T, 10) trajectory and (T,) mask, the
    marker's position (None: no marker), the seconds between recorded points, the touchdown's time
    (``Flight.landing_time``) and a caption."""

    design: int
    trajectory: np.ndarray
    mask: np.ndarray
    target: np.ndarray | None
    interval: float
    end_time: float
    caption: str = ""
    arm_path: np.ndarray | None = None  # (K, 7): the arm's joints at the frames of its swing, the plane in its hand


def flight_shot(flight: Flight, index: int, design: int, target, flight_config: FlightConfig, timestep: float,
                caption: str = "") -> Shot:  # fmt: skip
    """Throw ``index`` of a batch of flights (fields (B, ...)), flown with ``flight_config`` and
    physics steps of ``timestep`` s, as a shot of design ``design`` of the fleet."""
    return Shot(
        design=int(design), trajectory=np.asarray(flight.trajectory[index]), mask=np.asarray(flight.mask[index]),
        target=None if target is None else np.asarray(target, float),
        interval=flight_config.record_every(timestep) * timestep, end_time=float(flight.landing_time[index]),
        caption=caption,
    )  # fmt: skip


# --- pure pieces: times, poses, camera -----------------------------------------------------------


def point_times(mask: np.ndarray, interval: float, end_time: float) -> np.ndarray:
    """Times (n,) of the n valid points: one every ``interval`` s, the last (the touchdown, which
    falls between two record times) at ``end_time`` where that is known."""
    times = np.arange(int(np.sum(mask))) * interval
    if len(times) > 1 and np.isfinite(end_time):
        times[-1] = np.clip(end_time, times[-2] + 1e-6, times[-1])
    return times


def interpolate_qpos(trajectory: np.ndarray, times: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Free-joint qpos (F, 7) at times ``at`` from points (n, 10) at ``times``: positions linear,
    quaternions normalized-linear the short way round (points are about 0.1 s apart)."""
    at = np.clip(at, times[0], times[-1])
    position = np.stack([np.interp(at, times, trajectory[:, k]) for k in range(3)], axis=-1)
    i = np.clip(np.searchsorted(times, at, side="right") - 1, 0, len(times) - 2)
    w = ((at - times[i]) / (times[i + 1] - times[i]))[:, None]
    a, b = trajectory[i, 6:10], trajectory[i + 1, 6:10]
    b = np.where(np.sum(a * b, axis=-1, keepdims=True) < 0, -b, b)
    quat = (1 - w) * a + w * b
    return np.concatenate([position, quat / np.linalg.norm(quat, axis=-1, keepdims=True)], axis=-1)


def chase_camera(plane: np.ndarray, target: np.ndarray, start: np.ndarray, clip: ClipConfig) -> mujoco.MjvCamera:
    """A free camera behind the throw and to its side, looking at a point a quarter of the way from
    the plane to the target, as close as it can be with the plane inside the middle half of the
    picture and the target inside its middle 80%: both stay in view, the plane as large as that
    allows, and the camera closes in as they meet."""
    heading = np.degrees(np.arctan2(target[1] - start[1], target[0] - start[0]))
    azimuth, elevation = np.radians(heading + clip.azimuth), np.radians(clip.elevation)
    forward = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    right = np.array([np.sin(azimuth), -np.cos(azimuth), 0.0])
    up = np.cross(right, forward)
    lookat = plane + 0.25 * (target - plane)
    offsets = np.stack([plane - lookat, target - lookat])
    half_height = np.array([0.5, 0.8]) * np.tan(np.radians(FOVY / 2))  # the plane's and the target's margins
    half_width = half_height * clip.width / clip.height
    # A point p shows where |p.right| <= half_width * depth and |p.up| <= half_height * depth, at depth d + p.forward.
    needed = np.maximum(np.abs(offsets @ right) / half_width, np.abs(offsets @ up) / half_height) - offsets @ forward
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.lookat[:] = lookat
    camera.distance = max(1.0, float(needed.max()))
    camera.azimuth, camera.elevation = float(np.degrees(azimuth)), clip.elevation
    return camera


# --- the scene -----------------------------------------------------------------------------------


def render_model(clip: ClipConfig = ClipConfig()) -> mujoco.MjModel:
    """ppt's plane model (the base design; ``set_design`` swaps in another's geometry) over a
    checkered ground, under a sky and a sun, with an offscreen buffer of the clip's size."""
    spec = build_spec(base_design())
    spec.visual.global_.offwidth = max(clip.width, 640)
    spec.visual.global_.offheight = max(clip.height, 480)
    spec.add_texture(
        name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX, builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
        rgb1=[0.45, 0.65, 0.9], rgb2=[0.85, 0.9, 1.0], width=128, height=128,
    )  # fmt: skip
    spec.add_texture(
        name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.62, 0.7, 0.6], rgb2=[0.55, 0.63, 0.53], mark=mujoco.mjtMark.mjMARK_EDGE,
        markrgb=[0.8, 0.82, 0.8], width=256, height=256,
    )  # fmt: skip
    ground = spec.add_material(name="ground", texrepeat=[0.5, 0.5], texuniform=True)  # 1 m squares
    ground.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "grid"
    floor = spec.geom("ground")
    floor.material, floor.rgba, floor.size = "ground", [1.0, 1.0, 1.0, 1.0], [60.0, 60.0, 0.1]
    spec.visual.headlight.ambient, spec.visual.headlight.diffuse = [0.35] * 3, [0.5] * 3
    spec.worldbody.add_light(
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, pos=[0, 0, 20], dir=[0.3, 0.4, -1.0],
        diffuse=[0.6, 0.6, 0.6], castshadow=False,
    )  # fmt: skip
    return spec.compile()


def set_design(model: mujoco.MjModel, fleet: Fleet, index: int) -> None:
    """Give ``model``'s plane the geometry (geom sizes and poses) of design ``index`` of ``fleet``,
    whose designs need not be at hand: the fleet's models share the render model's geom order."""
    for name in GEOMETRY:
        value = np.asarray(getattr(fleet.model, name))
        getattr(model, name)[:] = value[index] if name in fleet.batched_fields else value


def _add_geom(scene: mujoco.MjvScene, kind: int, size, pos, rgba) -> mujoco.MjvGeom | None:
    if scene.ngeom >= scene.maxgeom:
        return None
    geom = scene.geoms[scene.ngeom]
    mujoco.mjv_initGeom(geom, kind, np.asarray(size, float), np.asarray(pos, float), np.eye(3).ravel(),
                        np.asarray(rgba, np.float32))  # fmt: skip
    geom.emission = 0.4  # markers stay bright in any light
    scene.ngeom += 1
    return geom


def _add_line(scene: mujoco.MjvScene, a: np.ndarray, b: np.ndarray, width: float, rgba) -> None:
    geom = _add_geom(scene, mujoco.mjtGeom.mjGEOM_LINE, np.zeros(3), np.zeros(3), rgba)
    if geom is not None:
        mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_LINE, width, a.astype(float), b.astype(float))


def decorate(scene: mujoco.MjvScene, path: np.ndarray, target: np.ndarray | None) -> None:
    """Add the target (a red ball on a pole), the path flown so far (a line) and its ground shadow."""
    if target is not None:
        _add_geom(scene, mujoco.mjtGeom.mjGEOM_SPHERE, [0.1, 0, 0], target, TARGET_RGBA)
        _add_line(scene, np.array([target[0], target[1], 0.0]), target, 3.0, TARGET_RGBA)
    shadow = path * np.array([1.0, 1.0, 0.0]) + np.array([0.0, 0.0, 0.003])
    for a, b in zip(path[:-1], path[1:]):
        _add_line(scene, a, b, 3.0, TRAIL_RGBA)
    for a, b in zip(shadow[:-1], shadow[1:]):
        _add_line(scene, a, b, 2.0, SHADOW_RGBA)


def _osmesa_loads() -> bool:
    """Whether PyOpenGL found OSMesa's library. Without it MuJoCo's OSMesa context fails half-built, and
    its ``__del__`` then prints 8 lines of ``Exception ignored in GLContext.__del__`` after the error."""
    from OpenGL import osmesa

    return bool(osmesa.OSMesaCreateContextExt)


def gl_problem() -> str | None:
    """Why MuJoCo cannot render offscreen here, found without touching OpenGL (a GLFW context that
    failed for want of a display can abort the process later); None where it may."""
    backend = os.environ.get("MUJOCO_GL")
    context = getattr(mujoco, "GLContext", None)
    if context is None:
        return f"MuJoCo has no OpenGL backend (MUJOCO_GL={backend or 'unset'}); {INSTALL}"
    if context.__module__.startswith("mujoco.osmesa") and not _osmesa_loads():
        return f"MUJOCO_GL=osmesa, but no OSMesa library loads here; {INSTALL}"
    headless = sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if context.__module__.startswith("mujoco.glfw") and headless:
        if backend is None and (found := ppt._gl_backend()) is not None:
            return f"MuJoCo was imported before ppt, without MUJOCO_GL: import ppt first or set MUJOCO_GL={found}"
        return f"MuJoCo found no EGL or OSMesa, and GLFW needs a display (MUJOCO_GL={backend or 'unset'}); {INSTALL}"
    return None


@contextlib.contextmanager
def open_renderer(model: mujoco.MjModel, width: int, height: int) -> Iterator[mujoco.Renderer]:
    """MuJoCo's offscreen renderer, closed after use; ``RenderError`` where no GL backend works."""
    problem = gl_problem()
    if problem is not None:
        raise RenderError(problem)
    try:
        renderer = mujoco.Renderer(model, height, width)
    except ValueError:
        raise
    except Exception as err:  # a backend that loads but cannot draw: ImportError, RuntimeError, mujoco.FatalError
        why = (str(err).strip().splitlines() or [type(err).__name__])[0]
        backend = os.environ.get("MUJOCO_GL", "unset")
        raise RenderError(f"MuJoCo cannot render offscreen (MUJOCO_GL={backend}: {why}); {INSTALL}") from None
    try:
        yield renderer
    finally:
        renderer.close()


def require_gl() -> None:
    """Raise ``RenderError`` now, before anything slow, where rendering cannot work."""
    with open_renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 16, 16):
        pass


@functools.cache
def _font(size: int):
    from PIL import ImageFont

    return ImageFont.load_default(size=size)


def _caption(frame: np.ndarray, text: str) -> np.ndarray:
    if not text:
        return frame
    from PIL import Image, ImageDraw

    image = Image.fromarray(frame)
    size = max(10, frame.shape[0] // 20)
    ImageDraw.Draw(image).text((6, 4), text, fill=(255, 255, 255), font=_font(size), stroke_width=max(1, size // 8),
                               stroke_fill=(0, 0, 0))  # fmt: skip
    return np.asarray(image)


def film(shots: Sequence[Shot], fleet: Fleet, clip: ClipConfig = ClipConfig(), model: mujoco.MjModel | None = None):
    """Frames (F, H, W, 3) uint8 of the shots one after another at ``clip.fps``, each held
    ``clip.hold`` s at its end. ``model``: the scene (default ``render_model(clip)``), whose plane
    takes each shot's design in turn."""
    model = render_model(clip) if model is None else model
    data = mujoco.MjData(model)
    arm_model = arm.build_arm_spec().compile() if any(s.arm_path is not None for s in shots) else None
    arm_data = None if arm_model is None else mujoco.MjData(arm_model)
    frames = []
    with open_renderer(model, clip.width, clip.height) as renderer:

        def draw(q: np.ndarray, camera: mujoco.MjvCamera, trail: np.ndarray, target, caption: str) -> None:
            data.qpos[:] = q
            mujoco.mj_kinematics(model, data)
            renderer.update_scene(data, camera)
            if arm_data is not None:  # the arm's bodies in the same scene, as its data stand
                mujoco.mjv_addGeoms(arm_model, arm_data, mujoco.MjvOption(), mujoco.MjvPerturb(),
                                    mujoco.mjtCatBit.mjCAT_ALL, renderer.scene)  # fmt: skip
            decorate(renderer.scene, trail, target)
            frames.append(_caption(renderer.render(), caption))

        for shot in shots:
            set_design(model, fleet, shot.design)
            points = np.asarray(shot.trajectory)[np.asarray(shot.mask)]
            times = point_times(shot.mask, shot.interval, shot.end_time)
            if len(times) < 2:
                continue  # diverged at once: nothing to show
            at = np.arange(0.0, times[-1] + 0.5 / clip.fps, 1.0 / clip.fps)
            qpos = interpolate_qpos(points, times, at)
            target = None if shot.target is None else np.asarray(shot.target, float)
            aim = points[-1, :3] if target is None else target
            wide = None if shot.arm_path is None else arm_camera(points, clip)
            for joints in [] if shot.arm_path is None else shot.arm_path:
                held = hold_in_hand(arm_model, arm_data, joints)
                draw(held, wide, held[None, :3], target, shot.caption)
            for t, q in zip(at, qpos):
                trail = np.concatenate([points[times < t, :3], q[None, :3]])
                draw(q, wide or chase_camera(q[:3], aim, points[0, :3], clip), trail, target, shot.caption)
            frames += [frames[-1]] * round(clip.hold * clip.fps)
    if not frames:
        raise ValueError("no shot has two valid points to film")
    return np.stack(frames)


def clip_path(path: str | Path) -> Path:
    """``path`` checked before anything is filmed: a .gif, or an .mp4 where imageio-ffmpeg is installed."""
    path = Path(path)
    if path.suffix not in (".gif", ".mp4"):
        raise ValueError(f"a clip is a .gif or an .mp4, got {path.name}")
    if path.suffix == ".mp4" and importlib.util.find_spec("imageio_ffmpeg") is None:
        raise RenderError("an MP4 needs imageio-ffmpeg (pip install imageio-ffmpeg); a .gif needs nothing")
    return path


def write_clip(frames: np.ndarray, path: str | Path, fps: float) -> Path:
    """A GIF (Pillow) or, where imageio-ffmpeg is installed, an MP4 of ``frames``, by the suffix."""
    path = clip_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gif":
        from PIL import Image

        images = [Image.fromarray(f).quantize(method=Image.Quantize.FASTOCTREE) for f in frames]  # 5x Pillow's default
        images[0].save(path, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
    else:
        import imageio_ffmpeg

        writer = imageio_ffmpeg.write_frames(str(path), frames.shape[2:0:-1], fps=fps, macro_block_size=1)
        with warnings.catch_warnings():  # JAX warns of any fork; ffmpeg's is an exec at once
            warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
            writer.send(None)
        for f in frames:
            writer.send(np.ascontiguousarray(f))
        writer.close()
    return path


# --- the arm's throw -----------------------------------------------------------------------------


def hold_in_hand(model: mujoco.MjModel, data: mujoco.MjData, joints: np.ndarray) -> np.ndarray:
    """The arm at ``joints`` (7,) and the plane's free joint (7,) in its hand: at the release site, in its frame."""
    data.qpos[:] = joints
    mujoco.mj_kinematics(model, data)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, data.site_xmat[arm.RELEASE_SITE])
    return np.concatenate([data.site_xpos[arm.RELEASE_SITE], quat])


def arm_camera(points: np.ndarray, clip: ClipConfig) -> mujoco.MjvCamera:
    """One camera for the arm's whole throw, from the side of the throw: the arm (its base at the origin,
    about a metre tall) and the path (n, 3) inside a sphere that fills the picture's height."""
    inside = np.concatenate([points[:, :3], [[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]])
    low, high = inside.min(axis=0), inside.max(axis=0)
    heading = np.degrees(np.arctan2(points[-1, 1] - points[0, 1], points[-1, 0] - points[0, 0]))
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.lookat[:] = (low + high) / 2
    camera.distance = max(1.0, 1.1 * float(np.linalg.norm(high - low)) / 2 / np.tan(np.radians(FOVY / 2)))
    camera.azimuth, camera.elevation = float(heading + 90.0), clip.elevation
    return camera


def arm_shot(launch: Sequence[float], fleet: Fleet, design: int, flight: FlightConfig, fps: float) -> Shot:
    """The arm's swing that gives ``launch`` (pitch deg, yaw deg, speed m/s: ``ppt.sim.arm_inverse``,
    corrected three times through MuJoCo C's swing), sampled at ``fps``, then design ``design``'s
    flight from the hand with the hand's spin; ``ValueError`` where the arm cannot give the launch."""
    model = arm.build_arm_spec().compile()
    asked = jnp.asarray([launch], jnp.float32)
    postures = jnp.asarray(arm_inverse.starting_postures(), jnp.float32)
    aim = arm_inverse.solve_release(arm_inverse.chain_of(model), asked, postures)
    if not float(aim.miss[0]) <= arm_inverse.REACHABLE:
        raise ValueError(f"the arm cannot give the launch (pitch, yaw, speed) = {tuple(launch)}: its joints' "
                         "speeds reach about 3.3 m/s (docs/arm.md)")  # fmt: skip
    motion = arm_inverse.realise(arm_inverse.c_swings(model), aim)
    swing = [np.asarray(x[0], np.float64) for x in (motion.start, motion.end, motion.duration, motion.release_time)]
    path = [swing[0]]
    arm.swing_c(model, mujoco.MjData(model), *swing, on_step=lambda d: path.append(d.qpos.copy()))
    release = motion.release
    heading = np.asarray(release.velocity[0]) * np.array([1.0, 1.0, 0.0])
    ahead = np.asarray(release.position[0]) + 5.0 * heading / max(float(np.linalg.norm(heading)), 1e-9)
    flown = throw(
        fleet.take(jnp.asarray([design])), arm.release_launch(release), jnp.asarray(ahead[None] * [1, 1, 0]), flight
    )
    errors = arm_inverse.launch_errors(release, asked)
    caption = f"arm: {launch[0]:.0f}, {launch[1]:.0f} deg, {launch[2]:.2f} m/s; off {float(errors.speed[0]):.3f} m/s"
    shot = flight_shot(flown, 0, design, None, flight, fleet.timestep, caption)
    every = max(1, round(1 / (fps * arm.TIMESTEP)))
    return dataclasses.replace(shot, arm_path=np.stack(path[::every] + [path[-1]]))


def arm_clip(launch: Sequence[float], path: str | Path, clip: ClipConfig = ClipConfig()) -> Path:
    """Film the arm giving ``launch`` to the base design and its flight (``arm_shot``) into ``path``."""
    clip_path(path)
    require_gl()
    fleet = build_fleet(base_design())
    frames = film([arm_shot(launch, fleet, 0, FlightConfig(), clip.fps)], fleet, clip)
    return write_clip(frames, path, clip.fps)


# --- the trained policy's throws -----------------------------------------------------------------


def clip_episodes(num_designs: int, episodes: int, planes: int, targets: int) -> np.ndarray:
    """Indices of evaluation episodes to film: the first ``targets`` episodes of each of the first
    ``planes`` designs (``evaluation_tasks`` gives episode e design e % num_designs)."""
    per_design = episodes // num_designs
    return np.array(
        [d + k * num_designs for d in range(min(planes, num_designs)) for k in range(min(targets, per_design))]
    )


def take_episodes(tasks: evaluation.EvalTasks, episodes: np.ndarray) -> evaluation.EvalTasks:
    return evaluation.EvalTasks(design=tasks.design[episodes], launch=tasks.launch[:, episodes],
                             target=tasks.target[:, episodes])  # fmt: skip


def policy_shots(
    config: TrainConfig, state: updates.TrainState, fleet: Fleet, rng: jax.Array, planes: int = 3, targets: int = 2
) -> list[Shot]:
    """The last throw (the one with the full history) of ``targets`` evaluation episodes on each of
    the first ``planes`` designs of ``fleet``, evaluated with ``rng`` as the run's evaluation is."""
    tasks = evaluation.evaluation_tasks(config, fleet.num_designs, rng)
    chosen = clip_episodes(fleet.num_designs, tasks.design.shape[0], planes, targets)
    tasks = take_episodes(tasks, chosen)
    _, flights, _ = jax.jit(functools.partial(evaluation.evaluation_flights, config=config))(state, fleet, tasks)
    last = jax.tree.map(lambda x: np.asarray(x[-1]), flights)
    return [
        flight_shot(last, e, d, tasks.target[-1, e], config.flight, fleet.timestep,
                    f"unseen plane {int(d) + 1}, throw {config.history + 1}: miss {float(last.min_distance[e]):.2f} m")
        for e, d in enumerate(np.asarray(tasks.design))
    ]  # fmt: skip


def policy_clip(config: TrainConfig, state, fleet: Fleet, rng: jax.Array, path: str | Path,
                clip: ClipConfig = ClipConfig(), planes: int = 3, targets: int = 2) -> Path:  # fmt: skip
    """Film the policy's throws (``policy_shots``) on ``fleet`` into ``path``."""
    clip_path(path)
    require_gl()
    frames = film(policy_shots(config, state, fleet, rng, planes, targets), fleet, clip)
    return write_clip(frames, path, clip.fps)


def clip_after_training(config: TrainConfig, state, fleet: Fleet, rng: jax.Array, run_dir: Path) -> Path | None:
    """The end-of-run clip in ``figures/``, or a one-line warning where nothing can render."""
    path = Path(run_dir) / "figures" / CLIP_NAME
    try:
        with stage(f"filming the agent's last throws on unseen planes ({path})"):
            return policy_clip(config, state, fleet, rng, path)
    except RenderError as err:
        print(f"warning: no clip of the throws: {err}", file=sys.stderr, flush=True)
        return None


def load_run(run_dir: Path) -> tuple[TrainConfig, updates.TrainState, Fleet]:
    """A run folder's config, its latest checkpoint's state and its unseen planes, rebuilt as
    ``python -m ppt.train --resume`` rebuilds them (nothing in the folder changes)."""
    run_dir = Path(run_dir)
    if not (run_dir / "config.json").exists():
        raise ConfigError(f"{run_dir} is not a run folder (no config.json)")
    config = read_config(run_dir / "config.json")
    found = checkpoints(run_dir)
    if not found:
        raise ConfigError(f"{run_dir} has no checkpoint to film")
    train_fleet, unseen = build_fleets(config, progress=True)
    practice = practice_source(config, train_fleet, progress=True)  # the estimator's bank, as trained
    trainer = learner.make_train(config, train_fleet, practice=practice)
    like = jax.eval_shape(trainer.init, jax.random.PRNGKey(0), trainer.data)
    return config, checkpoint.load(found[-1][1], like), unseen


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m ppt.render",
        description="Film a training run's agent throwing unseen planes at their evaluation targets, or the arm "
        "giving a launch (needs EGL or OSMesa).",
    )
    p.add_argument("run_dir", type=Path, nargs="?", help="a run folder of python -m ppt.train")
    p.add_argument("--arm", type=float, nargs=3, metavar=("PITCH", "YAW", "SPEED"),
                   help="film the arm's swing that gives this launch (degrees, m/s), the release and the flight")  # fmt: skip
    p.add_argument(
        "--out", type=Path, help=f"a .gif or .mp4 (default RUN_DIR/figures/{CLIP_NAME}; {ARM_CLIP_NAME} with --arm)"
    )
    p.add_argument("--planes", type=int, default=3, help="unseen planes to film")
    p.add_argument("--targets", type=int, default=2, help="evaluation episodes (targets) per plane")
    p.add_argument("--size", type=int, nargs=2, default=(480, 360), metavar=("WIDTH", "HEIGHT"))
    p.add_argument("--fps", type=float, default=ClipConfig.fps)
    args = p.parse_args(argv)
    if (args.run_dir is None) == (args.arm is None):
        p.error("give a run folder or --arm PITCH YAW SPEED, one of them")
    try:
        clip_path(args.out or CLIP_NAME)
        require_gl()
        clip = ClipConfig(width=args.size[0], height=args.size[1], fps=args.fps)
        if args.arm is not None:
            path = arm_clip(args.arm, args.out or ARM_CLIP_NAME, clip)
        else:
            config, state, unseen = load_run(args.run_dir)
            out = args.out or args.run_dir / "figures" / CLIP_NAME
            path = policy_clip(config, state, unseen, run_keys(config).evaluation, out, clip, args.planes, args.targets)
    except (RenderError, ConfigError, checkpoint.CheckpointError, FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
