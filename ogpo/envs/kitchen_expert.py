"""A closed-loop scripted expert for Franka Kitchen (`FrankaKitchen-v1`), and the three D4RL-style data regimes
built from it, so `kitchen-{complete,partial,mixed}` train without the Minari downloads.

Control. Damped least-squares IK on the env's own MuJoCo model and data drives the `end_effector` site (between
the fingers) to a pose target each step; the joint step is turned into the env's joint-velocity action. The env
moves each joint's position servo to `observed qpos + 2 * action * dt`, and the servo (gain kp, joint damping c)
only closes a fraction 1 - exp(-dt kp / c) of that gap in one 80 ms step (about 1/2 for the big joints), while
gravity pulls it short by qfrc_bias / kp: the action divides the step by that fraction and adds the gravity
offset, so the arm lands where the IK asked. Joints that would cross their limits drop out of the solve.

Subtasks. Each is a short list of stages (move to a pre-pose, reach, grip, work the object, let go, back off);
every stage recomputes its target from the current simulator state (handle sites, joint angles, the kettle's
pose), so the expert corrects the Gaussian action noise `rollout_demos` adds, and a stage ends on a state test
(pose reached, object at its goal), or gives the subtask up after a step budget.

    microwave      grasp the vertical handle and pull it round the door's hinge arc to -0.7 rad (goal -0.75); the
                   bar turns in the closed fingers, so the hand keeps pointing forward.
    kettle         lower the open gripper, fingers along y, over the kettle's top handle until the palm rests
                   on it, then slide the kettle along the hob, 1.2 cm a step, from the bottom-left to the top-left
                   burner; pressing down on the caged handle keeps it upright (lifting it by the round handle
                   let it slip and swing, and pushing its body made it spin).
    bottom burner  grasp the knob's fin and turn the wrist about the knob axis to -0.95 rad (goal -0.88).
    light switch   push the lever tip leftwards (-x) with the closed fingers.
    slide cabinet  push the door's handle rightwards (+x) with the closed fingers.

A subtask counts, as the env counts it, once its joints come within 0.3 of `OBS_ELEMENT_GOALS`; each work stage
drives well inside that (to 0.2 or less) before it lets go.

Data regimes (`REGIMES`), as D4RL's Kitchen data sets differ; every episode's plan is drawn from its reset seed:

    complete  every episode: microwave, kettle, light switch, slide cabinet, in that order; the episodes that
              miss one (the expert's failures, see below) are dropped, so fewer than asked for may come back.
    partial   half the episodes do all four; the others stop after the first 1-3 of them.
    mixed     four subtasks that are never the mixed task's set (microwave, kettle, bottom burner, light switch):
              one of those four is swapped for the slide cabinet.

Environment and labels. Every episode runs in one env that tracks all seven subtasks and never terminates on
its own (`terminate_on_tasks_completed=False`), so it reports what the episode really did; the episode ends when
its plan is done (or at the 280-step limit). Rewards, terminations and success are then relabelled to the
*task's* four subtasks, exactly what `FrankaKitchen-v1(tasks_to_complete=<task set>)` would have given on the
same trajectory: reward = task subtasks newly completed at the step, terminated once all four are done. An
episode whose plan ends first is truncated there. Observations are the env's 59-D vector with its own noise.

Measured here (`kitchen_demos(<task>, ..., 20, seed=0)`, action noise std 0.05, one process on 2 busy cores):

    regime    episodes kept  task success  mean length  return 0/1/2/3/4  planned subtasks done        episodes/s
    complete  19 / 20        19/19         259.5        0/0/0/0/19        (the dropped one: 3 of 4)     0.77
    partial   20 / 20         9/20         190.1        0/5/4/2/9         55/55                         1.15
    mixed     20 / 20         0/20         239.0        0/0/1/19/0        78/80 (kettle 11/12, slide    0.70
                                                                          cabinet 19/20)

The complete plan takes about 255 of the 280 steps, so noise that slows it costs the last subtask: complete
episodes kept 7/10 at noise std 0.1 and 0/10 at 0.2 (10 seeded episodes each). Where the default noise fails,
it is the kettle slide (the handle leaves the cage) or a slide cabinet still short of its goal at step 280.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import gymnasium
import numpy as np

from ogpo import OGPOError

ARM_JOINTS = 7
GRIP_OPEN, GRIP_CLOSE = 1.0, -1.0
"""Finger commands: the fingers' servos reach either end of their 4 cm range within one step."""

DEFAULT_NOISE_STD = 0.05
"""Std of the Gaussian noise on every action dimension (range [-1, 1]); 0.1 already loses 3 in 10 complete
episodes to the step limit (module docstring)."""

ALL_SUBTASKS = ("microwave", "kettle", "bottom burner", "light switch", "slide cabinet", "top burner",
                "hinge cabinet")
"""Every subtask the env knows; the rollout env tracks them all, so accidental completions are recorded too."""
ORDER = ("microwave", "bottom burner", "kettle", "light switch", "slide cabinet")
"""The order subtasks are done in: the knob before the kettle (turning the wrist back from the kettle's downward
grip to face a knob, just below it, stalls at the wrist's joint limits), the high slide cabinet last."""

FORWARD = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
"""The gripper's resting orientation: pointing +y (into the kitchen), fingers closing along x (the columns are
the site's x, y, z axes in the world: up, +x, +y)."""
DOWN = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
"""Pointing down (-z), fingers closing along y: the grip that cages the kettle's x-aligned top handle."""

MAX_STEP = 0.04
"""Largest end-effector move asked for in one step (m): about 0.5 m/s."""
MAX_TURN = 0.15
"""Largest rotation asked for in one step (rad)."""
DAMPING = 1e-3
"""Damped least-squares regulariser (squared): keeps joint steps bounded near singular poses."""
LIMIT_MARGIN = 0.02
"""Joints stop this far (rad) inside the env's position bounds."""
POSTURE_GAIN = 0.02
"""Null-space pull (per step) towards the env's initial arm posture, so the redundant elbow does not drift."""
STAGE_LIMIT = 80
"""Steps a stage may take before its subtask is given up and the expert moves on to the next."""


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def clip_norm(vector: np.ndarray, limit: float) -> np.ndarray:
    norm = np.linalg.norm(vector)
    return vector if norm <= limit else vector * (limit / norm)


def rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """[3] axis-angle vector (world frame) of the rotation taking `current` to `target`."""
    import mujoco

    quat, vel = np.zeros(4), np.zeros(3)
    mujoco.mju_mat2Quat(quat, (target @ current.T).reshape(-1))
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


class Scene:
    """Read access to the simulator state the stages aim from (noise-free, unlike the observation)."""

    def __init__(self, env):
        import mujoco

        self.mujoco = mujoco
        self.model, self.data = env.unwrapped.model, env.unwrapped.data
        self.site_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "end_effector")

    def site(self, name: str) -> np.ndarray:
        return self.data.site_xpos[self.model.site(name).id].copy()

    def joint(self, name: str) -> float:
        return float(self.data.qpos[self.model.jnt_qposadr[self.model.joint(name).id]])

    def anchor(self, name: str) -> np.ndarray:
        return self.data.xanchor[self.model.joint(name).id].copy()

    def kettle_position(self) -> np.ndarray:
        return self.data.qpos[23:26].copy()

    @property
    def position(self) -> np.ndarray:
        return self.data.site_xpos[self.site_id].copy()

    @property
    def rotation(self) -> np.ndarray:
        return self.data.site_xmat[self.site_id].reshape(3, 3).copy()

    @property
    def fingers(self) -> float:
        """Opening of the two fingers together (m)."""
        return float(self.data.qpos[7] + self.data.qpos[8])

    def goal_distance(self, subtask: str) -> float:
        """The env's completion measure: L2 distance of the subtask's joints to their goal."""
        from gymnasium_robotics.envs.franka_kitchen.kitchen_env import OBS_ELEMENT_GOALS, OBS_ELEMENT_INDICES

        return float(np.linalg.norm(self.data.qpos[OBS_ELEMENT_INDICES[subtask]] - OBS_ELEMENT_GOALS[subtask]))


class ArmController:
    """Pose targets for the end-effector site -> the env's 9-D joint-velocity action."""

    def __init__(self, env, scene: Scene):
        robot = env.unwrapped.robot_env
        model = scene.model
        self.scene = scene
        self.act_scale = robot.act_rng[:ARM_JOINTS] * robot.dt  # rad of servo target per unit of action
        self.kp = model.actuator_gainprm[:ARM_JOINTS, 0]
        self.response = 1.0 - np.exp(-robot.dt * self.kp / model.dof_damping[:ARM_JOINTS])
        self.home = robot.init_qpos[:ARM_JOINTS].copy()
        self.low = robot.robot_pos_bound[:ARM_JOINTS, 0] + LIMIT_MARGIN
        self.high = robot.robot_pos_bound[:ARM_JOINTS, 1] - LIMIT_MARGIN

    def joint_step(self, error: np.ndarray) -> np.ndarray:
        """[7] joint step achieving the 6-D pose `error`, with the joints it would push past a limit left out."""
        scene = self.scene
        jac_pos, jac_rot = np.zeros((3, scene.model.nv)), np.zeros((3, scene.model.nv))
        scene.mujoco.mj_jacSite(scene.model, scene.data, jac_pos, jac_rot, scene.site_id)
        jac = np.vstack([jac_pos, jac_rot])[:, :ARM_JOINTS]  # [6, 7]
        q = scene.data.qpos[:ARM_JOINTS]
        free = np.ones(ARM_JOINTS, dtype=bool)
        for _ in range(ARM_JOINTS):
            active = jac * free  # [6, 7], limited joints' columns zeroed
            inverse = active.T @ np.linalg.inv(active @ active.T + DAMPING * np.eye(6))  # [7, 6]
            null = np.eye(ARM_JOINTS) - inverse @ active
            step = (inverse @ error + null @ (POSTURE_GAIN * (self.home - q) * free)) * free
            blocked = ((q + step > self.high) & (step > 0)) | ((q + step < self.low) & (step < 0))
            if not blocked.any():
                break
            free &= ~blocked
        return step

    def action(self, position: np.ndarray, rotation: np.ndarray, grip: float, max_step: float = MAX_STEP) -> np.ndarray:
        scene = self.scene
        error = np.concatenate([clip_norm(position - scene.position, max_step),
                                clip_norm(rotation_error(rotation, scene.rotation), MAX_TURN)])
        servo = self.joint_step(error) / self.response + scene.data.qfrc_bias[:ARM_JOINTS] / self.kp
        arm = servo / self.act_scale
        arm /= max(1.0, np.abs(arm).max())  # keep the direction when a joint would saturate
        return np.concatenate([arm, [grip, grip]])


Target = Callable[[Scene], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class Stage:
    """One phase of a subtask: the pose to servo to (from the current scene), the finger command, and the test
    (scene, steps spent in the stage) that ends it."""

    name: str
    target: Target
    grip: float
    done: Callable[[Scene, int], bool]
    max_step: float = MAX_STEP


def _reached(target: Target, tolerance: float, turn_tolerance: float = 0.1) -> Callable[[Scene, int], bool]:
    """Within `tolerance` (m) of the target position and `turn_tolerance` (rad) of its orientation: a hand that
    arrives still turning would strike the handle or knob side-on."""

    def done(scene: Scene, steps: int) -> bool:
        position, rotation = target(scene)
        return bool(np.linalg.norm(position - scene.position) < tolerance
                    and np.linalg.norm(rotation_error(rotation, scene.rotation)) < turn_tolerance)

    return done


def _after(steps: int) -> Callable[[Scene, int], bool]:
    return lambda scene, count: count >= steps


def _fixed(position: np.ndarray, rotation: np.ndarray) -> Target:
    return lambda scene: (position, rotation)


def _back_off(direction: np.ndarray, distance: float, grip: float = GRIP_OPEN) -> list[Stage]:
    """Let go where the hand is, then withdraw `distance` along `direction` (held from the stage's start)."""
    start: dict[str, np.ndarray] = {}

    def retreat(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
        if "position" not in start:
            start["position"], start["rotation"] = scene.position, scene.rotation
        return start["position"] + distance * direction, start["rotation"]

    def hold(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
        start.clear()
        return scene.position, scene.rotation

    return [Stage("release", hold, grip, _after(2)), Stage("retreat", retreat, GRIP_OPEN, _reached(retreat, 0.03))]


def microwave_stages(scene: Scene) -> list[Stage]:
    hinge = scene.anchor("microwave")
    handle = scene.site("microhandle_site") - hinge  # [3] from the hinge, door closed (angle ~0)
    angle = -0.75  # the goal; the pull stops 0.05 short of it, where the arc is still within reach

    def on_arc(door_angle: float) -> np.ndarray:
        return hinge + rot_z(door_angle) @ handle

    approach = _fixed(on_arc(0.0) + [0.0, -0.12, 0.0], FORWARD)
    reach = _fixed(on_arc(0.0), FORWARD)

    def pull(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
        # The handle is a vertical bar, so the grasp pivots on it: only the position follows the arc.
        return on_arc(max(scene.joint("microwave") - 0.3, angle - 0.1)), FORWARD

    return [
        Stage("approach", approach, GRIP_OPEN, _reached(approach, 0.02)),
        Stage("reach", reach, GRIP_OPEN, _reached(reach, 0.01)),
        Stage("grasp", reach, GRIP_CLOSE, _after(3)),
        Stage("pull", pull, GRIP_CLOSE, lambda scene, steps: scene.joint("microwave") < angle + 0.05),
        *_back_off(np.array([0.0, -1.0, 0.0]), 0.1),
    ]


def kettle_stages(scene: Scene) -> list[Stage]:
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import OBS_ELEMENT_GOALS

    goal = OBS_ELEMENT_GOALS["kettle"][:3]
    handle_height = scene.site("kettle_site")[2]
    press = handle_height - 0.03  # below where the palm meets the handle: the hand keeps pressing down on it

    def above(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
        return scene.site("kettle_site") + [0.0, 0.0, 0.2], DOWN

    def lower(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
        # The fingers clear the 6.4 cm handle by 8 mm each side: descend only while centred over it.
        handle = scene.site("kettle_site")
        centred = np.linalg.norm(handle[:2] - scene.position[:2]) < 0.01
        return np.r_[handle[:2], press if centred else max(scene.position[2], handle[2] + 0.12)], DOWN

    def drag(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
        # Lead the handle towards the goal by a small step; x stays centred on the handle, which slides freely
        # along the bar, so the push acts through the kettle's middle and does not turn it.
        handle = scene.site("kettle_site")
        lead = clip_norm(goal[:2] - scene.kettle_position()[:2], 0.012)
        return np.array([handle[0], handle[1] + lead[1], press]), DOWN

    start = scene.position
    rise = _fixed(np.r_[start[:2], max(start[2], handle_height + 0.15)], scene.rotation)
    return [
        Stage("rise", rise, GRIP_OPEN, _reached(rise, 0.03)),  # clear of the hob before turning the hand down
        Stage("above", above, GRIP_OPEN, _reached(above, 0.01)),
        Stage("lower", lower, GRIP_OPEN, lambda scene, steps: scene.position[2] < handle_height + 0.01, 0.02),
        Stage("drag", drag, GRIP_OPEN, lambda scene, steps: scene.goal_distance("kettle") < 0.2),
        *_back_off(np.array([0.0, -0.6, 0.8]), 0.15),  # up and away from the hob knobs above the wrist
    ]


def _knob_stages(knob_joint: str, knob_site: str, subtask: str) -> Callable[[Scene], list[Stage]]:
    """Grasp a hob knob's fin from the front and turn the wrist about the knob axis (-y) to -0.95 rad."""
    turn = 0.95

    def stages(scene: Scene) -> list[Stage]:
        fin = scene.site(knob_site)  # [3] the centre of the knob's fin
        grasp = fin + [0.0, -0.035, 0.0]  # the fin sits between the finger tips
        approach = _fixed(grasp + [0.0, -0.1, 0.0], FORWARD)
        reach = _fixed(grasp, FORWARD)

        def twist(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
            aim = min(-scene.joint(knob_joint) + 0.3, turn + 0.1)
            return grasp, rot_y(aim) @ FORWARD

        return [
            Stage("approach", approach, GRIP_OPEN, _reached(approach, 0.02)),
            Stage("reach", reach, GRIP_OPEN, _reached(reach, 0.01)),
            Stage("grasp", reach, GRIP_CLOSE, _after(3)),
            Stage("turn", twist, GRIP_CLOSE, lambda scene, steps: scene.goal_distance(subtask) < 0.1),
            *_back_off(np.array([0.0, -1.0, 0.0]), 0.1),
        ]

    return stages


def _push_stages(site: str, side: float, depth: float, done: Callable[[Scene], bool]) -> Callable[[Scene], list[Stage]]:
    """Push a lever or handle along x (direction `-side`) with the closed fingers, starting `side` of it; `depth`:
    how far (m) the finger tips reach past the site along y."""

    def stages(scene: Scene) -> list[Stage]:
        start = scene.site(site) + [0.06 * side, depth - 0.046, 0.0]  # site 4.6 cm behind the finger tips
        approach = _fixed(start + [0.0, -0.1, 0.0], FORWARD)
        reach = _fixed(start, FORWARD)

        def push(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
            return np.r_[scene.position[0] - 0.025 * side, start[1:]], FORWARD  # slow enough to hold its height

        return [
            Stage("approach", approach, GRIP_CLOSE, _reached(approach, 0.02)),
            Stage("reach", reach, GRIP_CLOSE, _reached(reach, 0.01)),
            Stage("push", push, GRIP_CLOSE, lambda scene, steps: done(scene)),
            *_back_off(np.array([0.0, -1.0, 0.0]), 0.1, GRIP_CLOSE),
        ]

    return stages


SUBTASK_STAGES: dict[str, Callable[[Scene], list[Stage]]] = {
    "microwave": microwave_stages,
    "kettle": kettle_stages,
    "bottom burner": _knob_stages("knob_Joint_2", "knob2_site", "bottom burner"),
    "light switch": _push_stages("light_site", 1.0, 0.0,
                                 lambda scene: scene.goal_distance("light switch") < 0.1),
    "slide cabinet": _push_stages("slide_site", -1.0, 0.01, lambda scene: scene.joint("slide_cabinet") > 0.3),
}
"""The stage lists of the subtasks the expert can do (top burner and hinge cabinet are not scripted)."""


@dataclass
class KitchenExpert:
    """Runs a plan (an ordered tuple of subtasks) stage by stage; `act()` gives the next action."""

    env: object
    plan: tuple[str, ...] = ()
    scene: Scene = field(init=False)
    arm: ArmController = field(init=False)

    def __post_init__(self) -> None:
        self.scene = Scene(self.env)
        self.arm = ArmController(self.env, self.scene)

    def reset(self, plan: tuple[str, ...]) -> None:
        unknown = [subtask for subtask in plan if subtask not in SUBTASK_STAGES]
        if unknown:
            raise OGPOError(f"the kitchen expert has no script for {unknown}; it can do {sorted(SUBTASK_STAGES)}")
        self.plan, self.subtask, self.stages, self.stage, self.steps = plan, -1, [], 0, 0
        self._next_subtask()

    @property
    def finished(self) -> bool:
        """Whether the plan is over (done, or its remaining subtasks given up)."""
        return self.subtask >= len(self.plan)

    def _next_subtask(self) -> None:
        self.subtask += 1
        self.stages = SUBTASK_STAGES[self.plan[self.subtask]](self.scene) if self.subtask < len(self.plan) else []
        self.stage, self.steps = 0, 0

    def act(self) -> np.ndarray:
        scene = self.scene
        while self.stage < len(self.stages):
            stage = self.stages[self.stage]
            if self.steps >= STAGE_LIMIT:
                self._next_subtask()
            elif stage.done(scene, self.steps):
                self.stage, self.steps = self.stage + 1, 0
                if self.stage == len(self.stages):
                    self._next_subtask()
            else:
                break
        if self.finished:  # hold still
            return self.arm.action(scene.position, scene.rotation, GRIP_OPEN)
        self.steps += 1
        position, rotation = stage.target(scene)
        return self.arm.action(position, rotation, stage.grip, stage.max_step)


REGIMES = ("complete", "partial", "mixed")


def draw_plan(regime: str, task_subtasks: tuple[str, ...], rng: np.random.Generator) -> tuple[str, ...]:
    """The subtasks one episode of `regime` does, in `ORDER` (see the module docstring)."""
    if regime == "complete":
        return task_subtasks
    if regime == "partial":
        return task_subtasks if rng.random() < 0.5 else task_subtasks[: int(rng.integers(1, 4))]
    if regime == "mixed":
        swapped = task_subtasks[int(rng.integers(len(task_subtasks)))]
        chosen = (set(task_subtasks) - {swapped}) | {"slide cabinet"}
        return tuple(subtask for subtask in ORDER if subtask in chosen)
    raise OGPOError(f"unknown Kitchen data regime {regime!r}; pick one of {', '.join(REGIMES)}")


class _ExpertEpisodes(gymnasium.Wrapper):
    """The rollout env: runs the expert's plan, relabels rewards and ends to the task's subtasks (module
    docstring), and keeps each finished episode's Minari record in `episodes`."""

    def __init__(self, env, task_subtasks: tuple[str, ...], regime: str):
        super().__init__(env)
        self.task_subtasks, self.regime = task_subtasks, regime
        self.expert = KitchenExpert(env)
        self.episodes: list[dict[str, np.ndarray]] = []

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        plan = draw_plan(self.regime, self.task_subtasks, np.random.default_rng([seed or 0, 1]))
        self.expert.reset(plan)
        self._rows = {"observation": [obs], "actions": [], "rewards": [], "terminations": [], "truncations": [],
                      "success": [False], "completed": [[]]}
        return np.asarray(obs["observation"], dtype=np.float32), {**info, "success": False}

    def step(self, action: np.ndarray):
        obs, _, _, truncated, info = self.env.step(np.asarray(action, dtype=np.float64))
        done = set(info["episode_task_completions"])
        reward = float(len(set(info["step_task_completions"]) & set(self.task_subtasks)))
        success = done >= set(self.task_subtasks)
        truncated = bool(truncated or (self.expert.finished and not success))
        rows = self._rows
        for key, value in (("observation", obs), ("actions", action), ("rewards", reward), ("terminations", success),
                           ("truncations", truncated), ("success", success),
                           ("completed", list(info["step_task_completions"]))):
            rows[key].append(value)
        if success or truncated:
            self.episodes.append(self._record())
        flat = np.asarray(obs["observation"], dtype=np.float32)
        return flat, reward, success, truncated, {**info, "success": success}

    def _record(self) -> dict[str, np.ndarray]:
        """The finished episode in Minari's layout; goals only for the task's subtasks, as the task env has them."""
        rows = self._rows
        record = {"observations/observation": np.stack([o["observation"] for o in rows["observation"]])}
        for subtask in self.task_subtasks:
            record[f"observations/achieved_goal/{subtask}"] = np.stack(
                [o["achieved_goal"][subtask] for o in rows["observation"]])
            record[f"observations/desired_goal/{subtask}"] = np.stack(
                [o["desired_goal"][subtask] for o in rows["observation"]])
        record["actions"] = np.stack(rows["actions"]).astype(np.float32)
        record["rewards"] = np.asarray(rows["rewards"], dtype=np.float64)
        record["terminations"] = np.asarray(rows["terminations"], dtype=bool)
        record["truncations"] = np.asarray(rows["truncations"], dtype=bool)
        record["infos/success"] = np.asarray(rows["success"], dtype=bool)
        for subtask in ALL_SUBTASKS:
            record[f"infos/step_task_completions/{subtask}"] = np.array([subtask in c for c in rows["completed"]])
        return record


def _env_spec_json(task_subtasks: tuple[str, ...], max_episode_steps: int) -> str:
    """The task env's spec as Minari records it (`EnvSpec.to_json`): what the relabelled episodes were scored by."""
    import dataclasses

    spec = gymnasium.spec("FrankaKitchen-v1")
    return dataclasses.replace(spec, kwargs={**spec.kwargs, "tasks_to_complete": list(task_subtasks)},
                               max_episode_steps=max_episode_steps).to_json()


def kitchen_demos(task_name: str, subtasks: tuple[str, ...], dataset_id: str, num_episodes: int, seed: int,
                  noise_std: float = DEFAULT_NOISE_STD):
    """Roll the expert for `num_episodes` episodes of `task_name`'s data regime (its name's suffix), labelled for
    the task's `subtasks`, with Gaussian action noise: a `MinariDemoSet` that `write_demos` writes as the Minari
    data set `dataset_id`. Recording conventions: `ogpo.envs.experts.rollout_demos`."""
    from ogpo.data.minari import MinariDemoSet
    from ogpo.envs.adroit import import_gymnasium_robotics
    from ogpo.envs.experts import rollout_demos
    from ogpo.envs.kitchen import MAX_EPISODE_STEPS

    import_gymnasium_robotics()
    regime = task_name.removeprefix("kitchen-")
    # Every subtask tracked and no termination by the env: it reports what the episode did; the wrapper relabels.
    env = gymnasium.make("FrankaKitchen-v1", tasks_to_complete=list(ALL_SUBTASKS), terminate_on_tasks_completed=False,
                         max_episode_steps=MAX_EPISODE_STEPS, disable_env_checker=True)
    episodes = _ExpertEpisodes(env, subtasks, regime)
    source = (f"{task_name} scripted IK expert ({regime} regime, {num_episodes} episodes, seed {seed}, noise std "
              f"{noise_std})")
    metadata = {
        "dataset_id": dataset_id, "env_spec": _env_spec_json(subtasks, MAX_EPISODE_STEPS),
        "data_format": "hdf5", "algorithm_name": f"ogpo.envs.kitchen_expert ({regime} regime)",
        "expert": {"regime": regime, "seed": seed, "noise_std": noise_std},
    }
    demos = rollout_demos(episodes, lambda obs, info, reset_seed: None, lambda obs, info: episodes.expert.act(),
                          num_episodes, seed, noise_std, MAX_EPISODE_STEPS, (-1.0, 1.0), source, env_meta=metadata)
    keep = demos.success if regime == "complete" else np.ones(demos.num_episodes, dtype=bool)
    if not keep.any():
        raise OGPOError(f"{source}: no episode completed all four subtasks, so the complete regime has none to keep; "
                        f"lower the noise std or roll more episodes")
    kept = demos.select_episodes(keep)  # complete: only the episodes that did all four, as D4RL's set
    return MinariDemoSet(kept.observations, kept.actions, kept.rewards, kept.episode_ends, kept.success,
                         kept.source, kept.env_meta,
                         episodes=tuple(record for record, k in zip(episodes.episodes, keep) if k))
