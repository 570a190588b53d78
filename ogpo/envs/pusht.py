"""Push-T on gym-pusht's `gym_pusht/PushT-v0`, diffusion_policy's task: `pusht` (5-D state, dense coverage reward)
and `pusht-keypoints` (block keypoints, sparse reward: the OGPO authors' `pusht-keypoints-v0`).

A disc agent (radius 15) pushes a T-shaped block to a fixed goal pose (x 256, y 256, angle pi/4) in a 512x512
arena. The action is the agent's target position in pixels, [0, 512]^2, tracked by a PD controller at 10 Hz;
the observation is `[agent_x, agent_y, block_x, block_y, block_angle]` (the layout of diffusion_policy's
`pusht_cchi_v7_replay.zarr` `data/state`), cast to float32. The reward is the env's own coverage reward,
`clip(coverage / 0.95, 0, 1)` where coverage is the fraction of the goal T's area the block covers; success is
coverage > 0.95 (the env's `is_success`), where the env terminates. 300 steps, as in diffusion_policy.

`pusht-keypoints` observes diffusion_policy's keypoint layout, `[block keypoints (9 x 2), agent_x, agent_y]` (20-D),
the 9 keypoints fixed in the block's frame (`block_keypoints_local`) and moved with its pose; its reward is sparse,
-1 per step and 0 on the step that reaches coverage > 0.95 (the authors' `rew_fn='sparse'`). The authors' env
appends a visibility mask of 20 ones (keypoint_visible_rate 1.0), constant and so left out here. Public data
(`pusht_cchi_v7_replay.zarr`) maps to it through `Task.from_dataset`: keypoints are recomputed from `data/state`, as
the authors' loader does, and rewards relabelled sparse.

Nothing is rendered: with `obs_type="state"` the env draws only when `render()` is called (videos).

Demonstrations: diffusion_policy's `pusht/pusht_cchi_v7_replay.zarr` and LeRobot's `lerobot/pusht` (human
teleoperation), or locally `Task.expert`: a scripted push planner that reads the simulator state (`_PushPlanner`,
rolled by `scripted_demos`). With `expert(50, seed=0)` (action noise std 2 px) it succeeded in 50/50 episodes,
mean (min-max) length 93.9 (46-156) steps, and still 50/50 at noise std 5 px (mean length 102.8); about 0.5 s per
episode on one core.

Measured here (2 shared cores, one process, uniform random actions, through the wrapper): ~3600 env steps/s.
"""

from __future__ import annotations

import functools
import heapq
import math
import os
from dataclasses import replace
from typing import Any

import gymnasium
import numpy as np

from ogpo import OGPOError
from ogpo.data.demoset import DemoSet
from ogpo.envs.experts import rollout_demos
from ogpo.envs.frames import image_env
from ogpo.envs.registry import RENDER_SIZE, FrameSpec, Task, register, with_ogpo_recipe

OBS_DIM, ACT_DIM, MAX_EPISODE_STEPS = 5, 2, 300
ARENA = 512.0
GOAL_POSE = (256.0, 256.0, np.pi / 4)
"""The env's fixed goal pose of the block, (x, y, angle)."""


class _PushTConvention(gymnasium.Wrapper):
    """Float32 state observations, actions clipped to the arena, bool `info["success"]`; reward/termination kept."""

    def __init__(self, env: gymnasium.Env):
        super().__init__(env)
        self.observation_space = gymnasium.spaces.Box(
            np.zeros(OBS_DIM, np.float32), np.array([ARENA, ARENA, ARENA, ARENA, 2 * np.pi], np.float32),
            dtype=np.float32,
        )
        self.action_space = gymnasium.spaces.Box(0.0, ARENA, (ACT_DIM,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        obs, info = self.env.reset(seed=seed, options=options)
        info["success"] = False
        return np.asarray(obs, dtype=np.float32), info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        # The env does not bound its PD target itself; keep it inside the arena the action space declares.
        action = np.clip(np.asarray(action, dtype=np.float64), 0.0, ARENA)
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["success"] = bool(info["is_success"])
        info["score"] = float(info["coverage"])  # diffusion_policy's metric: an episode's best coverage
        return np.asarray(obs, dtype=np.float32), float(reward), bool(terminated), bool(truncated), info


def _import_gym_pusht() -> None:
    # pygame (imported by gym-pusht for drawing) greets on stdout at import; nothing here draws.
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)


def _make_env(render: bool = False, render_size: int = RENDER_SIZE) -> gymnasium.Env:
    _import_gym_pusht()

    # The passive checker only re-reports the float64 observation space, which the wrapper replaces.
    size = {"visualization_width": render_size, "visualization_height": render_size} if render else {}
    env = gymnasium.make(
        "gym_pusht/PushT-v0", obs_type="state", max_episode_steps=MAX_EPISODE_STEPS, disable_env_checker=True, **size,
    )
    return _PushTConvention(env)


# --- Keypoint observations and the sparse reward (`pusht-keypoints`) -------------------------------------------

NUM_BLOCK_KEYPOINTS = 9
KEYPOINT_OBS_DIM = 2 * NUM_BLOCK_KEYPOINTS + 2


@functools.cache
def block_keypoints_local() -> np.ndarray:
    """[9, 2] block-frame keypoints by diffusion_policy's construction (`PymunkKeypointManager`): the T filled in
    pixels at position (256, 300), angle 0 on a 512x512 canvas, farthest-point sampling of its pixel coordinates from
    a start drawn by `default_rng(0)`, then each point shifted by U(0, 1) from the same generator."""
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    import pygame

    canvas = pygame.Surface((int(ARENA), int(ARENA)))
    canvas.fill((255, 255, 255))
    origin = np.array([256.0, 300.0])
    for box in _T_BOXES:
        pygame.draw.polygon(canvas, (119, 136, 153), [tuple(np.round(corner + origin)) for corner in box])
    filled = (pygame.surfarray.array3d(canvas).transpose(1, 0, 2) != 255).any(-1)  # [row = y, col = x]
    rows, cols = np.nonzero(filled)  # row-major, as boolean indexing of the image orders pixels
    points = np.stack([cols, rows], 1).astype(np.float64) - origin  # [P, 2] block-frame (x, y)
    rng = np.random.default_rng(0)
    chosen = [int(rng.choice(len(points)))]
    nearest = np.linalg.norm(points - points[chosen[0]], axis=1)  # [P] distance to the closest chosen point
    for _ in range(NUM_BLOCK_KEYPOINTS - 1):
        chosen.append(int(np.argmax(nearest)))
        nearest = np.minimum(nearest, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return points[chosen] + rng.uniform(0, 1, size=(NUM_BLOCK_KEYPOINTS, 2))


def keypoint_observation(states: np.ndarray) -> np.ndarray:
    """States [..., 5] (agent x, y, block x, y, angle) -> keypoint observations [..., 20] (block keypoints, agent)."""
    states = np.asarray(states, dtype=np.float64)
    angle = states[..., 4]
    cos, sin = np.cos(angle)[..., None], np.sin(angle)[..., None]  # [..., 1]
    local = block_keypoints_local()  # [9, 2]
    world = np.stack([cos * local[:, 0] - sin * local[:, 1], sin * local[:, 0] + cos * local[:, 1]], -1)
    world = world + states[..., None, 2:4]  # [..., 9, 2]
    return np.concatenate([world.reshape(*states.shape[:-1], -1), states[..., :2]], -1).astype(np.float32)


def sparse_reward(success: bool) -> float:
    """The authors' Push-T reward: -1 per step until the step that reaches the coverage threshold, which pays 0."""
    return 0.0 if success else -1.0


class _KeypointObservations(gymnasium.Wrapper):
    """`pusht-keypoints`: keypoint observations of the state env and its sparse reward."""

    def __init__(self, env: gymnasium.Env):
        super().__init__(env)
        self.observation_space = gymnasium.spaces.Box(0.0, ARENA, (KEYPOINT_OBS_DIM,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        state, info = self.env.reset(seed=seed, options=options)
        return keypoint_observation(state), {**info, "state": state}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        state, _, terminated, truncated, info = self.env.step(action)
        return keypoint_observation(state), sparse_reward(info["success"]), terminated, truncated, {**info, "state": state}


def _make_keypoint_env(render: bool = False) -> gymnasium.Env:
    return _KeypointObservations(_make_env(render))


def keypoints_from_dataset(demos: DemoSet) -> DemoSet:
    """Push-T episodes with 5-D states (diffusion_policy's `data/state`, the `pusht` task's demos) as `pusht-keypoints`
    episodes: keypoint observations, the states kept as `sim_states`, and sparse rewards (-1 per step, 0 on the last
    step of a successful episode, as the authors label the zarr). Keypoint observations pass through unchanged."""
    if demos.obs_dim == KEYPOINT_OBS_DIM:
        return demos
    if demos.obs_dim != OBS_DIM:
        raise OGPOError(
            f"{demos.source or 'demonstrations'}: pusht-keypoints needs the 5-D Push-T state (agent x, y, block x, y, "
            f"angle) to place the block keypoints, but the episodes have {demos.obs_dim}-D observations (LeRobot's "
            f"lerobot/pusht stores only the agent position); pass diffusion_policy's pusht_cchi_v7_replay.zarr")
    rewards = np.full(len(demos.observations), -1.0, np.float32)
    rewards[demos.episode_ends[demos.success] - 1] = 0.0
    return replace(demos, observations=keypoint_observation(demos.observations), rewards=rewards,
                   sim_states=demos.observations, source=f"{demos.source} as Push-T keypoints, sparse reward")


# --- Scripted expert -------------------------------------------------------------------------------------------

DEFAULT_NOISE_STD = 2.0
"""Std (pixels) of the Gaussian noise added to every expert action before clipping to the arena; the planner is
closed-loop and corrects for it."""

_T_BOXES = (
    np.array([(-60, 0), (60, 0), (60, 30), (-60, 30)], dtype=np.float64),
    np.array([(-15, 30), (15, 30), (15, 120), (-15, 120)], dtype=np.float64),
)
"""gym-pusht's (and diffusion_policy's) T: the bar and the stem, in the block's body frame."""
_T_OUTLINE = np.array(
    [(-60, 0), (60, 0), (60, 30), (15, 30), (15, 120), (-15, 120), (-15, 30), (-60, 30)], dtype=np.float64,
)
"""The T's outline in the block's body frame (counter-clockwise): gym-pusht's bar and stem boxes joined."""
_AGENT_RADIUS = 15.0
_REACH = (23.0, 488.0)
"""Range of agent-centre coordinates clear of the arena walls (at 5 and 506, 2 px thick)."""
_APPROACH_GAP = 4.0
"""Pre-contact clearance between the agent disc and the block face it is about to push."""
_PUSH_STEPS = 3
_PUSH_DEPTHS = (1.0, 3.0, 8.0, 20.0, 40.0)
"""How far behind the face (pixels) the agent's PD target sits while pushing: from nudges to long shoves."""
_TRAVEL_COST = 0.01
"""Pose-error pixels one pixel of walking to a contact point is worth (scaled down near the goal)."""


def _rotation(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


def _to_world(position: np.ndarray, angle: float, local: np.ndarray) -> np.ndarray:
    """Block-frame points to world coordinates; pymunk's body position is the block frame's origin."""
    return np.asarray(local) @ _rotation(angle).T + np.asarray(position)


def _pose_error(position: np.ndarray, angle: float, goal: np.ndarray) -> float:
    """Mean distance (pixels) between the T's outline vertices at a pose and at the goal pose."""
    here = _to_world(position, angle, _T_OUTLINE)
    return float(np.linalg.norm(here - _to_world(goal[:2], goal[2], _T_OUTLINE), axis=1).mean())


def _contact_candidates(spacing: float = 10.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """(point, outward normal) pairs in the block frame, about `spacing` apart along every edge of the outline."""
    candidates = []
    for start, end in zip(_T_OUTLINE, np.roll(_T_OUTLINE, -1, axis=0)):
        length = float(np.linalg.norm(end - start))
        direction = (end - start) / length
        normal = np.array([direction[1], -direction[0]])  # outward for a counter-clockwise outline
        count = max(1, round(length / spacing))
        candidates += [(start + direction * (k + 0.5) / count * length, normal) for k in range(count)]
    return candidates


_CANDIDATES = _contact_candidates()


class _PushPlanner:
    """Greedy push planner on the simulator state: pick the push that best reduces the pose error, walk there
    around the block, push, repeat.

    Every plan tries each contact candidate at each push depth in a scratch copy of the physics (the agent
    starting at rest at the candidate's pre-contact point, pushing along the inward normal for `_PUSH_STEPS`
    steps) and ranks pushes by the drop in `_pose_error` less a travel cost along the shortest path to the
    pre-contact point (a visibility graph around the block inflated by the agent's radius). On arrival the
    chosen push is simulated again from the agent's actual state to settle its depth; a push that would not
    help is dropped and another planned. No model of the contact mechanics is needed: gym-pusht damps all
    velocity every physics step, so the block moves only while pushed, and the scratch physics (same walls, same
    PD control) predicts a push closely from the poses and the agent's velocity alone.
    """

    def __init__(self, env: gymnasium.Env):
        from gym_pusht.envs.pusht import PushTEnv

        self._sim = env.unwrapped
        self._goal = np.array(GOAL_POSE)  # fixed by gym-pusht (PushTEnv._setup)
        self._scratch = PushTEnv(obs_type="state")
        self._scratch._setup()  # builds the pymunk space without drawing anything
        self.reset()

    def reset(self) -> None:
        self._phase = "plan"
        self._plan: tuple[int, float] = (0, _PUSH_DEPTHS[0])  # candidate index, push depth
        self._pushes_left = 0
        self._dropped: set[int] = set()

    def act(self) -> np.ndarray:
        """The agent's next target position, from the current simulator state."""
        sim = self._sim
        agent = np.array(sim.agent.position)
        block, angle = np.array(sim.block.position), float(sim.block.angle)
        if self._phase == "plan":
            self._plan = self._choose(agent, block, angle)
            self._phase = "approach"
        index, depth = self._plan
        point, normal = _CANDIDATES[index]
        if self._phase == "approach":
            pre_contact = _to_world(block, angle, point + normal * (_AGENT_RADIUS + _APPROACH_GAP))
            if np.linalg.norm(pre_contact - agent) >= 5.0:
                return self._walk(agent, pre_contact, block, angle)
            error = _pose_error(block, angle, self._goal)
            gain, depth = max(
                (error - _pose_error(*self._simulate(agent, np.array(sim.agent.velocity), block, angle, index, d),
                                     self._goal), d)
                for d in _PUSH_DEPTHS
            )
            if gain <= 0:  # the push would not help from here after all: plan another
                self._dropped.add(index)
                self._phase = "plan"
                return self.act()
            self._dropped.clear()
            self._plan, self._phase, self._pushes_left = (index, depth), "push", _PUSH_STEPS
        self._pushes_left -= 1
        if self._pushes_left <= 0:
            self._phase = "plan"
        return _to_world(block, angle, point + normal * (_AGENT_RADIUS - depth))

    def _simulate(self, agent: np.ndarray, velocity: np.ndarray, block: np.ndarray, angle: float, index: int,
                  depth: float) -> tuple[np.ndarray, float]:
        """Block pose after pushing candidate `index` at `depth` for `_PUSH_STEPS` steps, in the scratch physics."""
        env = self._scratch
        point, normal = _CANDIDATES[index]
        target_local = point + normal * (_AGENT_RADIUS - depth)
        # Angle before position: pymunk rotates about the centre of gravity, which is not the body origin.
        env.block.angle, env.block.position = angle, tuple(block)
        env.block.velocity, env.block.angular_velocity = (0.0, 0.0), 0.0
        env.agent.position, env.agent.velocity = tuple(agent), tuple(velocity)
        substeps = int(1 / (env.dt * env.control_hz))
        for _ in range(_PUSH_STEPS):
            tx, ty = _to_world(env.block.position, env.block.angle, target_local)
            for _ in range(substeps):  # gym-pusht's PD control of the agent, as in PushTEnv.step
                (px, py), (vx, vy) = env.agent.position, env.agent.velocity
                env.agent.velocity = (vx + (env.k_p * (tx - px) - env.k_v * vx) * env.dt,
                                      vy + (env.k_p * (ty - py) - env.k_v * vy) * env.dt)
                env.space.step(env.dt)
        return np.array(env.block.position), float(env.block.angle)

    def _choose(self, agent: np.ndarray, block: np.ndarray, angle: float) -> tuple[int, float]:
        import shapely.geometry as sg

        error = _pose_error(block, angle, self._goal)
        outline = sg.Polygon(_to_world(block, angle, _T_OUTLINE))
        gains = []
        for index, (point, normal) in enumerate(_CANDIDATES):
            pre_contact = _to_world(block, angle, point + normal * (_AGENT_RADIUS + _APPROACH_GAP))
            reachable = all(_REACH[0] <= v <= _REACH[1] for v in pre_contact)
            # Contacts in the T's inner corners have no room for the disc.
            if index in self._dropped or not reachable or outline.distance(sg.Point(pre_contact)) < _AGENT_RADIUS + 1:
                continue
            for depth in _PUSH_DEPTHS:
                after = self._simulate(pre_contact, np.zeros(2), block, angle, index, depth)
                gains.append((error - _pose_error(*after, self._goal), index, depth, pre_contact))
        if not gains:
            if self._dropped:  # every reachable candidate was dropped: start afresh
                self._dropped.clear()
                return self._choose(agent, block, angle)
            return 0, _PUSH_DEPTHS[0]  # nothing reachable (never seen): walk towards a face and replan
        # Path lengths cost a visibility-graph search each: only for the best few contacts.
        gains.sort(key=lambda g: -g[0])
        travel_cost = _TRAVEL_COST * min(1.0, error / 30.0)
        best, tried = None, set()
        for gain, index, depth, pre_contact in gains:
            if index in tried:
                continue
            tried.add(index)
            score = gain - travel_cost * self._path(agent, pre_contact, block, angle)[1]
            if best is None or score > best[0]:
                best = (score, index, depth)
            if len(tried) == 8:
                break
        return best[1], best[2]

    def _path(self, start: np.ndarray, goal: np.ndarray, block: np.ndarray, angle: float
              ) -> tuple[list[np.ndarray] | None, float]:
        """Shortest path from `start` to `goal` that keeps the agent off the block: (waypoints, length)."""
        import shapely.geometry as sg

        outline = sg.Polygon(_to_world(block, angle, _T_OUTLINE))
        keep_out = outline.buffer(_AGENT_RADIUS - 0.5, join_style=2)
        nodes = [np.array(p) for p in outline.buffer(_AGENT_RADIUS + 5.0, join_style=2).exterior.coords[:-1]]
        points = [start] + [p for p in nodes if all(_REACH[0] <= v <= _REACH[1] for v in p)] + [goal]

        def clear(a: np.ndarray, b: np.ndarray) -> bool:
            return not keep_out.intersects(sg.LineString([a, b]))

        if clear(start, goal):
            return [goal], float(np.linalg.norm(goal - start))
        last = len(points) - 1
        dist, prev, heap = [math.inf] * len(points), [-1] * len(points), [(0.0, 0)]
        dist[0] = 0.0
        while heap:  # Dijkstra over the inflated outline's corners
            d, i = heapq.heappop(heap)
            if i == last:
                break
            if d > dist[i]:
                continue
            for j in range(1, len(points)):
                if j != i and clear(points[i], points[j]):
                    nd = d + float(np.linalg.norm(points[j] - points[i]))
                    if nd < dist[j]:
                        dist[j], prev[j] = nd, i
                        heapq.heappush(heap, (nd, j))
        if dist[last] == math.inf:
            return None, math.inf
        waypoints, j = [], last
        while j != 0:
            waypoints.append(points[j])
            j = prev[j]
        return waypoints[::-1], dist[last]

    def _walk(self, agent: np.ndarray, target: np.ndarray, block: np.ndarray, angle: float) -> np.ndarray:
        """Next waypoint towards `target` around the block; first step clear if the agent is against it."""
        import shapely.geometry as sg
        from shapely.ops import nearest_points

        outline = sg.Polygon(_to_world(block, angle, _T_OUTLINE))
        if outline.distance(sg.Point(agent)) < _AGENT_RADIUS - 0.5:
            nearest = np.array(nearest_points(outline, sg.Point(agent))[0].coords[0])
            away = agent - nearest
            return agent + away / (np.linalg.norm(away) + 1e-9) * 25.0
        waypoints, _ = self._path(agent, target, block, angle)
        return target if waypoints is None else waypoints[0]


def scripted_demos(num_episodes: int, seed: int, noise_std: float = DEFAULT_NOISE_STD) -> DemoSet:
    """Roll the scripted push planner for `num_episodes` episodes with Gaussian action noise (pixels).

    Recording conventions: `ogpo.envs.experts.rollout_demos`; an episode stops at success or the 300-step limit.
    """
    env = _make_env()
    planner = _PushPlanner(env)
    return rollout_demos(
        env, lambda obs, info, seed: planner.reset(), lambda obs, info: planner.act(), num_episodes, seed,
        noise_std, MAX_EPISODE_STEPS, (0.0, ARENA),
        f"pusht scripted push planner ({num_episodes} episodes, seed {seed}, noise std {noise_std} px)",
    )

def scripted_keypoint_demos(num_episodes: int, seed: int, noise_std: float = DEFAULT_NOISE_STD) -> DemoSet:
    """The push planner's episodes as `pusht-keypoints` demonstrations (the same rollouts as `scripted_demos`).

    Only successful episodes are kept: they are written in diffusion_policy's zarr layout, which has no success
    flags and is read as all successful (the planner succeeded in 50/50 seeded episodes)."""
    demos = keypoints_from_dataset(scripted_demos(num_episodes, seed, noise_std))
    return demos.select_episodes(demos.success)


_STATE_TASK = register(Task(
    name="pusht",
    suite="pusht",
    obs_dim=OBS_DIM,
    act_dim=ACT_DIM,
    max_episode_steps=MAX_EPISODE_STEPS,
    make_env=_make_env,
    make_render_env=functools.partial(_make_env, render=True),
    reward=(
        "the env's coverage reward clip(coverage / 0.95, 0, 1) each step; success = coverage > 0.95, which ends "
        "the episode"
    ),
    demo_source=(
        "diffusion_policy pusht_cchi_v7_replay.zarr / LeRobot lerobot/pusht (human teleoperation); locally a "
        f"scripted push planner on the simulator state, action noise std {DEFAULT_NOISE_STD} px"
    ),
    expert=scripted_demos,
    action_low=0.0,
    action_high=ARENA,
    datasets=("pusht/pusht_cchi_v7_replay.zarr", "lerobot/pusht"),
))


_KEYPOINT_RECIPE = {"critic.discount": 0.95, "policy.obs_norm": "minmax", "policy.obs_clip": 2.0}
# The cpu preset's 3x256 policy at lr 1e-4 on 100 demonstrations stays at 0.0 BC success through 20k steps (mean
# best coverage 0.15); the paper's 4x512 at lr 3e-4 on 200 reaches 0.20 by 20k (README "Per-task recipes").
_KEYPOINT_CPU_BC = {"policy.hidden_dim": 512, "policy.num_layers": 4, "pretrain.lr": 3e-4, "pretrain.num_demos": 200,
                    "pretrain.max_steps": 60_000, "pretrain.eval_every": 2000}

register(replace(
    _STATE_TASK,  # the same arena, actions and episode limit
    name="pusht-keypoints",
    obs_dim=KEYPOINT_OBS_DIM,
    make_env=_make_keypoint_env,
    make_render_env=functools.partial(_make_keypoint_env, render=True),
    reward="-1 per step, 0 on the step that reaches coverage > 0.95, which ends the episode (the authors' sparse reward)",
    demo_source=(
        "diffusion_policy pusht_cchi_v7_replay.zarr, keypoints recomputed from data/state; locally the scripted push "
        "planner's episodes, written in that zarr layout"
    ),
    expert=scripted_keypoint_demos,
    demo_file="demos.zarr",
    datasets=("pusht/pusht_cchi_v7_replay.zarr",),
    from_dataset=keypoints_from_dataset,
    # scripts/ogpo/pusht.sh: discount 0.95 for every method; OGPO clones the success buffer at weight 0.1 and trains
    # no critic on it. Its wrapper scales observations by the fixed 2x/512 - 1; min-max over the demos is the near match.
    defaults={"paper": _KEYPOINT_RECIPE, "cpu": {**_KEYPOINT_RECIPE, **_KEYPOINT_CPU_BC}},
    algo_defaults=with_ogpo_recipe({}, {"actor.bc_weight": 0.1, "actor.critic_on_success": False}),
))


# --- Push-T from pixels (`pusht-image`) --------------------------------------------------------------------------

IMAGE_SIZE = 96
"""diffusion_policy's image Push-T: 96x96 RGB frames (`data/img`) beside the agent's position."""


def _make_image_env() -> gymnasium.Env:
    return image_env(_make_env(render=True, render_size=IMAGE_SIZE), lambda env: env.render()[None])


def scripted_image_demos(num_episodes: int, seed: int, noise_std: float = DEFAULT_NOISE_STD) -> DemoSet:
    """`scripted_demos`'s episodes with each step's 96x96 frame as `images["image"]` (gym-pusht's own drawing, as
    diffusion_policy's image zarr stores it), successful episodes only (the zarr layout has no success flags)."""
    env = _make_env(render=True, render_size=IMAGE_SIZE)
    planner, frames = _PushPlanner(env), []

    def act(obs, info) -> np.ndarray:
        frames.append(env.render())
        return planner.act()

    demos = rollout_demos(
        env, lambda obs, info, seed: planner.reset(), act, num_episodes, seed, noise_std, MAX_EPISODE_STEPS,
        (0.0, ARENA), f"pusht scripted push planner with 96x96 frames ({num_episodes} episodes, seed {seed})",
    )
    demos = replace(demos, images={"image": np.stack(frames)})
    return demos.select_episodes(demos.success)


register(replace(
    _STATE_TASK,
    name="pusht-image",
    make_env=_make_image_env,
    make_render_env=_make_image_env,  # its videos are the 96x96 observations
    frames=FrameSpec(("image",), IMAGE_SIZE),
    actor_state=(0, 1),  # the agent's position; the block's pose is privileged (critic.obs full_state)
    expert=scripted_image_demos,
    demo_file="demos.zarr",
    demo_source="diffusion_policy pusht_cchi_v7_replay.zarr with `data/img` (human teleoperation); locally the "
                "scripted push planner with gym-pusht's 96x96 frames",
    datasets=("pusht/pusht_cchi_v7_replay.zarr",),
))
