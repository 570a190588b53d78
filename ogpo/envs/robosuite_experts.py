"""Closed-loop scripted experts for robomimic's `lift`, `can` and `square`, from privileged robosuite state.

Each expert is a small phase machine over one pick-and-place skeleton shared by the three tasks:

    hover above the grasp point -> descend -> close until both finger pads touch the object -> carry the object
    through the task's waypoints -> (can, square) open -> retreat upwards

Every step recomputes the command from the simulator's current state (grip-site pose, object and handle poses,
contacts), so the experts correct the Gaussian action noise added to their commands. The carry phase servoes the
*object's* position and yaw, not the gripper's, so an off-centre grasp or a small slip is compensated; a lost grasp
sends the expert back to hovering over the object for a new one, and a nut that misses the peg is lifted and
realigned. The gripper is held pointing straight down; only its yaw (the direction the fingers close along) varies.

    lift    grasp the cube across two opposite faces and lift it; success is the cube 4 cm above the table.
    can     grasp the can around its middle, lift it over the bin walls, carry it over its quadrant of the
            right-hand bin (`PickPlace.not_in_bin` for object id 3: x in [bin2_x, bin2_x + 0.195], y in
            [bin2_y, bin2_y + 0.245]) 5 cm in from the corner nearest the robot (the quadrant's centre is out of
            the arm's reach), lower it to just above the floor, release and lift the gripper clear (success also
            needs the grip site more than 4.2 cm from the can).
    square  grasp the square nut's handle across its width, lift the nut above the square peg (top at z = 0.95),
            turn it so its square hole is axis-aligned with the peg (hole half-width 22.75 mm, peg 16 mm: under
            7 mm of clearance), centre the hole over the peg, lower the nut down the peg, release and retreat;
            success needs the nut centre within 3 cm of the peg axis and below z = 0.87 (near the table).

Measured with `expert_demos(name, 50, seed=0)` at the default noise std (0.1), one process on a shared CPU core
(wall time per episode includes building the env once):

    task     success   episode length mean / min / max (limit)   wall time per episode
    lift     50/50     31.5 / 27 / 37 (300)                      0.25 s
    can      50/50     113.0 / 81 / 222 (300)                    1.05 s
    square   50/50     113.9 / 87 / 181 (400)                    1.07 s

At noise std 0.2 (20 episodes, seed 0) lift and can still succeed 20/20, square 18/20 (mean length 226).

`expert_image_demos` records the same episodes with camera frames (robomimic's image observations); rendering
them, not simulating, then sets the pace (see its docstring).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ogpo import OGPOError
from ogpo.data.demoset import DemoSet
from ogpo.envs.experts import rollout_demos
from ogpo.envs.registry import get_task

DEFAULT_NOISE_STD = 0.1
"""Std of the Gaussian noise added to every action dimension (the action range is [-1, 1]); see the table above."""

OPEN, CLOSE = -1.0, 1.0
"""Gripper commands. The Panda gripper only reads the sign and moves its fingers a tenth of their range per step."""

POS_GAIN = 4.0
"""Position command per unit of (error / the controller's largest step, 5 cm). Under robomimic's OSC gains a
25 cm move with gain 4 overshoots by 8 mm and settles within 2 mm about 15 steps after arriving; gain 2 overshoots
by 11 mm and settles slower. Errors above 1.25 cm saturate at the action bound (about 1.2 cm of travel per step)."""
ORI_GAIN = 1.5
"""Orientation command per unit of (axis-angle error / the largest rotation step, 0.5 rad)."""

HOME_YAW = np.pi / 2
"""Finger direction of robomimic's start pose (fingers closing along world y)."""
WRIST_YAW_RANGE = (0.2, 3.0)
"""Finger directions (unwrapped, radians) the arm holds cleanly while moving over the nut's start area, measured
by commanding each yaw from the start pose: below, the last joint reaches its limit; above, the controller turns
the forearm (joints 5-6) instead and loses the pose. Less than a half turn wide, so a grasp may exceed it a little."""


# --------------------------------------------------------------------------------------------------------------
# Motion primitives: every command an expert sends goes through `Arm.pose_action`.


def _wrap(angle: float, period: float = 2 * np.pi) -> float:
    """`angle` wrapped into [-period/2, period/2)."""
    return (angle + period / 2) % period - period / 2


def _yaw_of(axis: np.ndarray) -> float:
    return float(np.arctan2(axis[1], axis[0]))


def _gripper_down(yaw: float) -> np.ndarray:
    """Grip-site rotation pointing straight down with the fingers closing along the world direction `yaw`.

    The Panda's fingers close along the grip site's x axis and approach along its z axis; robomimic's start pose
    is this frame at HOME_YAW.
    """
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])


def _rotvec(rotation: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix (the shortest rotation; a half turn picks one of its two senses)."""
    skew = np.array([rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0], rotation[1, 0] - rotation[0, 1]])
    sin_angle, cos_angle = np.linalg.norm(skew) / 2, (np.trace(rotation) - 1) / 2
    if sin_angle > 1e-6:
        return skew / (2 * sin_angle) * np.arctan2(sin_angle, cos_angle)
    if cos_angle > 0:
        return np.zeros(3)
    axis = (rotation + np.eye(3))[:, np.argmax(np.diag(rotation))]  # a half turn: R + I = 2 a a^T
    return np.pi * axis / np.linalg.norm(axis)


class Arm:
    """The single Panda arm of a robosuite env: grip-site pose, grasp test, and the action moving it to a pose."""

    def __init__(self, sim_env):
        self.sim_env = sim_env
        self.robot = sim_env.robots[0]
        self.site = self.robot.eef_site_id["right"]
        controller = self.robot.part_controllers["right"]
        # The step one action of 1 asks for (robomimic: 5 cm and 0.5 rad), read from the controller so an env
        # rebuilt from a file's `env_args` with other limits is still commanded in metres and radians.
        self.max_step = np.asarray(controller.output_max, dtype=np.float64)

    @property
    def pos(self) -> np.ndarray:
        return self.sim_env.sim.data.site_xpos[self.site].copy()

    @property
    def rotation(self) -> np.ndarray:
        return self.sim_env.sim.data.site_xmat[self.site].reshape(3, 3).copy()

    @property
    def yaw(self) -> float:
        """World direction the fingers close along."""
        return _yaw_of(self.rotation[:, 0])

    def pose_action(self, pos: np.ndarray, yaw: float, gripper: float) -> np.ndarray:
        """The action moving the grip site towards `pos`, pointing down with the fingers along `yaw`.

        A proportional step on the remaining error, clipped per axis to the action bounds (per axis, so a small
        sideways correction keeps its full authority during a long vertical move). The controller's frame is the
        robot base, which robomimic's tasks keep axis-aligned with the world.
        """
        pos_error = pos - self.pos
        ori_error = _rotvec(_gripper_down(yaw) @ self.rotation.T)
        return np.clip(np.concatenate([
            POS_GAIN * pos_error / self.max_step[:3],
            ORI_GAIN * ori_error / self.max_step[3:],
            [gripper],
        ]), -1.0, 1.0)

    def holds(self, model) -> bool:
        """Both finger pads touch `model` (robosuite's own grasp test)."""
        return bool(self.sim_env._check_grasp(gripper=self.robot.gripper["right"], object_geoms=model))


# --------------------------------------------------------------------------------------------------------------
# The pick-and-place phase machine.


@dataclass(frozen=True)
class Waypoint:
    """Where the carried object's reference point goes next, and when it counts as there."""

    pos: np.ndarray
    tolerance: float
    yaw: float | None = None
    """Target object yaw, or None to keep the gripper's current yaw."""
    yaw_tolerance: float = np.inf
    max_speed: float = np.inf
    """Largest object speed (m/s) at which it counts as there: a precise waypoint must be held, not passed through
    (the arm overshoots by up to a centimetre when it stops from full speed)."""
    abort_xy: float = np.inf
    """Horizontal error beyond which the object is taken back to the previous waypoint (a nut resting on the peg
    top instead of around it)."""


class PickPlaceExpert:
    """Hover, descend, grasp, carry through `waypoints`, then release and retreat (or hold on, `release=False`).

    Subclasses name the object and say where to grasp it and where to carry it. Call `reset` after each env reset
    and `act` once per step.
    """

    hover_height = 0.10
    """Height above the grasp point from which the gripper descends vertically (clears the object and bin walls)."""
    close_steps = 6
    """Steps of closing before the grasp is tested (the fingers need about 5 to meet a 2-5 cm wide object)."""
    grasp_timeout = 15
    """Steps of closing after which a grasp that still misses the object is given up and retried."""
    release_steps = 6
    """Steps to open fully (before rising from a failed grasp, or after placing)."""
    release = True

    def __init__(self, sim_env):
        self.sim_env = sim_env
        self.arm = Arm(sim_env)

    # ---- per-task geometry ----------------------------------------------------------------------------------
    @property
    def model(self):
        """The robosuite object model that is carried: its root body is the reference, its geoms are grasped."""
        raise NotImplementedError

    def grasp_point(self) -> np.ndarray:
        """Where the grip site closes on the object (default: the object's reference point)."""
        return self.object_pose()[0]

    def grasp_yaw(self) -> float:
        """Finger direction for the grasp, unwrapped (the gripper turns to it by the shortest way)."""
        raise NotImplementedError

    def plan(self) -> None:
        """Discrete choices for the next grasp, made once per approach so they cannot chatter between steps."""

    def waypoints(self, start: np.ndarray) -> list[Waypoint]:
        """Waypoints for the object grasped at position `start`."""
        raise NotImplementedError

    def object_pose(self) -> tuple[np.ndarray, float]:
        """Position of the object's root body and the yaw of its x axis."""
        data, body = self.sim_env.sim.data, self.sim_env.sim.model.body_name2id(self.model.root_body)
        return data.body_xpos[body].copy(), _yaw_of(data.body_xmat[body].reshape(3, 3)[:, 0])

    def object_speed(self) -> float:
        return float(np.linalg.norm(self.sim_env.sim.data.get_body_xvelp(self.model.root_body)))

    # ---- the phase machine ----------------------------------------------------------------------------------
    def reset(self) -> None:
        self.route, self.leg = [], 0
        self._enter("hover")

    def _enter(self, phase: str) -> None:
        self.phase, self.phase_steps = phase, 0
        if phase == "hover":
            self.plan()

    def act(self) -> np.ndarray:
        """The next action (noise-free, in [-1, 1]) from the current simulator state."""
        self._advance()
        self.phase_steps += 1
        return self._command()

    def _advance(self) -> None:
        """Phase transitions, each tested on the current state, so a disturbance sends the machine back."""
        arm = self.arm
        if self.phase == "hover":
            error = self.grasp_point() - arm.pos
            if np.linalg.norm(error[:2]) < 0.01 and abs(_wrap(self.grasp_yaw() - arm.yaw)) < 0.1:
                self._enter("descend")
        elif self.phase == "descend":
            error = self.grasp_point() - arm.pos
            if np.linalg.norm(error[:2]) > 0.02:
                self._enter("hover")  # the object moved (nudged by a finger): line up again from above
            elif np.linalg.norm(error) < 0.01:
                self._enter("close")
        elif self.phase == "close":
            if self.phase_steps >= self.close_steps and arm.holds(self.model):
                self.route, self.leg = self.waypoints(self.object_pose()[0]), 0
                self._enter("carry")
            elif self.phase_steps >= self.grasp_timeout:
                self._enter("regrasp")
        elif self.phase == "regrasp" and self.phase_steps >= self.release_steps:
            self._enter("hover")
        elif self.phase == "carry":
            if not arm.holds(self.model):
                self._enter("regrasp")
                return
            waypoint = self.route[self.leg]
            pos, yaw = self.object_pose()
            if np.linalg.norm((waypoint.pos - pos)[:2]) > waypoint.abort_xy:
                self.leg -= 1
            elif (np.linalg.norm(waypoint.pos - pos) < waypoint.tolerance
                  and (waypoint.yaw is None or abs(_wrap(waypoint.yaw - yaw)) < waypoint.yaw_tolerance)
                  and self.object_speed() < waypoint.max_speed):
                if self.leg + 1 < len(self.route):
                    self.leg += 1
                elif self.release:
                    self._enter("release")
        elif self.phase == "release" and self.phase_steps >= self.release_steps:
            self._enter("retreat")

    def _command(self) -> np.ndarray:
        arm, up = self.arm, np.array([0.0, 0.0, 1.0])
        if self.phase == "hover":
            return arm.pose_action(self.grasp_point() + self.hover_height * up, self.grasp_yaw(), OPEN)
        if self.phase in ("descend", "close"):
            return arm.pose_action(self.grasp_point(), self.grasp_yaw(), CLOSE if self.phase == "close" else OPEN)
        if self.phase == "carry":
            # Servo the object: the grip site moves by the object's remaining error and turns by its remaining yaw
            # error, which absorbs the grasp's offset and any slip.
            waypoint = self.route[self.leg]
            pos, yaw = self.object_pose()
            turn = 0.0 if waypoint.yaw is None else _wrap(waypoint.yaw - yaw)
            return arm.pose_action(arm.pos + (waypoint.pos - pos), arm.yaw + turn, CLOSE)
        if self.phase == "release":
            return arm.pose_action(arm.pos, arm.yaw, OPEN)
        # regrasp and retreat: open and rise, so the fingers neither drag the object along nor knock it over
        return arm.pose_action(arm.pos + 0.03 * up, arm.yaw, OPEN)


class LiftExpert(PickPlaceExpert):
    """Grasp the cube across two faces and lift it (the episode ends at success, 4 cm above the table)."""

    release = False

    @property
    def model(self):
        return self.sim_env.cube

    def grasp_yaw(self) -> float:
        # Fingers close along a face normal: the cube's x axis or a quarter turn of it, whichever is nearest home.
        return HOME_YAW + _wrap(self.object_pose()[1] - HOME_YAW, np.pi / 2)

    def waypoints(self, start: np.ndarray) -> list[Waypoint]:
        table = self.sim_env.model.mujoco_arena.table_offset[2]
        return [Waypoint(np.array([start[0], start[1], table + 0.12]), tolerance=0.01)]


class CanExpert(PickPlaceExpert):
    """Pick the can from the left bin and place it in its quadrant of the right bin."""

    carry_height = 0.97
    """Can-centre height while carrying: the can's bottom (4 cm below) clears the 0.9 m bin walls by 3 cm. Much
    higher is out of the Panda's reach over the target bin."""
    inset = 0.05
    """How far inside its quadrant the can goes, from the dividers (1 cm half-thick; the can's radius is 2.5 cm)."""

    @property
    def model(self):
        return self.sim_env.objects[self.sim_env.object_id]

    def grasp_yaw(self) -> float:
        return HOME_YAW  # a cylinder: any finger direction does

    def waypoints(self, start: np.ndarray) -> list[Waypoint]:
        env = self.sim_env
        # The can's quadrant spans [bin2_x, bin2_x + 0.195] x [bin2_y, bin2_y + 0.245]; its centre is beyond the
        # arm's reach, so the can goes near the quadrant's corner closest to the robot, `inset` from both dividers.
        assert env.object_id == env.object_to_id["can"]
        target = env.bin2_pos[:2] + self.inset
        floor = env.bin2_pos[2] + 0.02  # top of the bin's floor slab (2 cm half-thick)
        return [
            Waypoint(np.array([start[0], start[1], self.carry_height]), tolerance=0.03),  # straight up
            Waypoint(np.array([target[0], target[1], self.carry_height]), tolerance=0.02),  # over the quadrant
            Waypoint(np.array([target[0], target[1], floor + 0.05]), tolerance=0.015),  # 1 cm above the floor
        ]


class SquareExpert(PickPlaceExpert):
    """Grasp the square nut by its handle and put it around the square peg."""

    carry_height = 1.0
    """Nut-centre height while carrying: its underside (1 cm below) clears the peg top (0.95 m) by 4 cm."""
    placed_yaws = (np.pi / 2, np.pi, -np.pi / 2)
    """Nut yaws to put it on the peg at: the square hole fits at every quarter turn, but at yaw 0 the handle points
    away from the robot, 28 cm past the peg, beyond the arm's reach."""

    @property
    def model(self):
        return self.sim_env.nuts[self.sim_env.nut_id]

    def grasp_point(self) -> np.ndarray:
        return self.sim_env.sim.data.site_xpos[self.sim_env.object_site_ids[self.sim_env.nut_id]].copy()

    def plan(self) -> None:
        # The handle sticks out along the nut's x axis and the fingers close across it, along the nut's y axis:
        # at nut yaw plus or minus a quarter turn. That side and the placed yaw fix where the wrist ends up (grasp
        # yaw + the nut's turn), so take the pair turning the nut least with both wrist yaws in range.
        yaw = self.object_pose()[1]
        low, high = WRIST_YAW_RANGE

        def cost(side: float, placed: float) -> float:
            grasp = low + (yaw + side - low) % (2 * np.pi)
            final = grasp + _wrap(placed - yaw)
            out_of_range = max(0.0, grasp - high) + max(0.0, low - final) + max(0.0, final - high)
            return abs(_wrap(placed - yaw)) + 10.0 * out_of_range

        self.side, self.placed_yaw = min(
            ((side, placed) for side in (np.pi / 2, -np.pi / 2) for placed in self.placed_yaws),
            key=lambda choice: cost(*choice),
        )

    def grasp_yaw(self) -> float:
        # Follows the nut's current yaw (a finger may nudge it on the way down), on the planned side.
        low = WRIST_YAW_RANGE[0]
        return low + (self.object_pose()[1] + self.side - low) % (2 * np.pi)

    def waypoints(self, start: np.ndarray) -> list[Waypoint]:
        peg = self.sim_env.sim.data.body_xpos[self.sim_env.peg1_body_id]
        table = self.sim_env.table_offset[2]
        return [
            Waypoint(np.array([start[0], start[1], self.carry_height]), tolerance=0.03),
            # Over the peg, within 4 mm and 3 degrees (of 7 mm clearance) and slow, so the hole goes around it.
            Waypoint(np.array([peg[0], peg[1], self.carry_height]), tolerance=0.004, yaw=self.placed_yaw,
                     yaw_tolerance=np.deg2rad(3), max_speed=0.1),
            # Down the peg to 3 cm above the table, still servoing the hole onto the peg axis; a nut more than 8 mm
            # off has landed on the peg top, and goes back up to be realigned.
            Waypoint(np.array([peg[0], peg[1], table + 0.03]), tolerance=0.01, yaw=self.placed_yaw, abort_xy=0.008),
        ]


EXPERTS: dict[str, type[PickPlaceExpert]] = {"lift": LiftExpert, "can": CanExpert, "square": SquareExpert}


def expert_demos(name: str, num_episodes: int, seed: int, noise_std: float = DEFAULT_NOISE_STD) -> DemoSet:
    """Roll the scripted expert of task `name` (lift, can or square) with Gaussian action noise.

    Recording conventions (seeds, noise, what each step records): `ogpo.envs.experts.rollout_demos`, here with
    the MuJoCo state of every step; an episode stops at success or the task's step limit.
    """
    return _roll_expert(name, num_episodes, seed, noise_std)


IMAGE_SIZE = 96
"""Default side of recorded camera frames (diffusion_policy's image tasks; robomimic's image data sets use 84)."""


def expert_image_demos(name: str, num_episodes: int, seed: int, cameras: tuple[str, ...] = ("agentview",),
                       size: int = IMAGE_SIZE, noise_std: float = DEFAULT_NOISE_STD) -> DemoSet:
    """`expert_demos` that also records each step's frame of every camera in `cameras`, [size, size, 3] uint8,
    upright as robomimic's image data sets store them; written by `write_demos(..., ".hdf5")` they form a robomimic
    image file (`obs/<camera>_image` and `env_args` camera fields).

    The frames are rendered in the state each step's observation was taken in, and rendering leaves the
    simulation untouched, so the episodes are exactly `expert_demos`'s. Rendering needs an offscreen OpenGL
    backend (chosen here; EGL or OSMesa without a display) and costs far more than simulating: with Mesa's
    software EGL on a shared CPU core, about 7 frames/s at 84 or 96 pixels, so a 32-step lift episode takes ~5 s.
    Stored gzip-compressed by the robomimic writer, a 96x96 agentview frame takes about 11 KB (27.6 KB raw),
    written twice per step (`obs` and `next_obs`).
    """
    from ogpo.video import prepare_rendering

    if not cameras:
        raise OGPOError("expert_image_demos needs at least one camera (e.g. cameras=('agentview',)); for "
                        "demonstrations without images use expert_demos")
    prepare_rendering(get_task(name))
    return _roll_expert(name, num_episodes, seed, noise_std, cameras, size)


def _roll_expert(name: str, num_episodes: int, seed: int, noise_std: float, cameras: tuple[str, ...] = (),
                 size: int = IMAGE_SIZE) -> DemoSet:
    """The expert's rollouts, with `cameras`' frames (rendered before each step's action) when any are given."""
    if name not in EXPERTS:
        raise OGPOError(f"no scripted robosuite expert for task {name!r}; there are experts for {', '.join(EXPERTS)}")
    import robosuite  # the task's env has imported it already

    from ogpo.data.robomimic_hdf5 import camera_env_args

    task = get_task(name)
    env = task.make_render_env() if cameras else task.make_env()
    expert = EXPERTS[name](env.sim_env)
    frames = {camera: [] for camera in cameras}  # camera -> [H, W, 3] per recorded step

    def act(obs, info) -> np.ndarray:
        # rollout_demos asks for one action per recorded step, in the state its observation came from.
        for camera in cameras:
            frames[camera].append(env.camera_image(camera, size))
        return expert.act()

    # The model is compiled once per env (`hard_reset=False`), so one MJCF serves every episode as `model_file`.
    model_xml = env.sim_env.sim.model.get_xml()
    views = f", {'/'.join(cameras)} {size}x{size} images" if cameras else ""
    env_meta = {**env.env_args, "env_version": robosuite.__version__}
    demos = rollout_demos(
        env, lambda obs, info, seed: expert.reset(), act, num_episodes, seed, noise_std,
        task.max_episode_steps, (-1.0, 1.0),
        (f"{name} robosuite scripted expert demonstrations ({num_episodes} episodes, seed {seed}, "
         f"noise std {noise_std}{views})"),
        sim_state=env.sim_state, env_meta=env_meta,
    )
    if not cameras:
        return dataclasses.replace(demos, model_xml=model_xml)
    images = {camera: np.stack(frames[camera]) for camera in cameras}  # camera -> [N, size, size, 3]
    return dataclasses.replace(demos, model_xml=model_xml, images=images, env_meta=camera_env_args(env_meta, images))
