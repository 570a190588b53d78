"""Image observations: replay memory per transition, env steps/s with rendering, and the encoder's cost.

What is measured
----------------
* Replay memory: a `ReplayBuffer` with camera frames is allocated for the authors' image tasks (robomimic
  agentview 96x96, tool_hang sideview 240x240, transport's two shoulder cameras 96x96, Push-T 96x96), with a
  proprioceptive state and the full low-dim state in its vectors. Printed: bytes per stored transition (every
  tensor the buffer allocates, divided by its capacity), that figure over the raw uint8 frame bytes plus the
  transition's vectors (the target is at most 1.05), and transitions per GiB.
* Env steps/s with rendering: random actions in robomimic lift with one agentview frame rendered per step
  (`RobomimicEnv.camera_image`, MuJoCo offscreen; Mesa's software EGL on a machine without a GPU), and in Push-T
  with gym-pusht's pygame drawing at 96x96; plain stepping of the same envs for comparison.
* Encoder cost: `ImpalaEncoder` forward + backward on a batch of 256 frames, and DrQ's `random_shift`, as
  milliseconds (median of `--repeats`), the learner's extra cost per critic or actor batch.
* Learner cost per env step: OGPO+'s critic update, actor update and acting call at the cpu preset on
  lift-image (replay of random frames), combined at the preset's UTD, with the critics' own image encoder
  (`critic.obs image`) and with the privileged full-state critic (`critic.obs full_state`).

Usage: python benchmarks/image_observations.py [--steps 100] [--repeats 10] [--threads 1]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch

from ogpo.buffers import ReplayBuffer
from ogpo.encoders import ImpalaEncoder, random_shift

# (name, frame shape [V, H, W, 3], proprioceptive state dim, full low-dim state dim, action dim)
LAYOUTS = [
    ("lift-image (agentview 96)", (1, 96, 96, 3), 9, 19, 7),
    ("square-image (agentview 96)", (1, 96, 96, 3), 9, 23, 7),
    ("tool_hang-image (sideview 240)", (1, 240, 240, 3), 9, 53, 7),
    ("transport-image (2 shoulder 96)", (2, 96, 96, 3), 18, 59, 14),
    ("pusht-image (96)", (1, 96, 96, 3), 2, 5, 2),
]


def buffer_bytes(buffer: ReplayBuffer) -> int:
    tensors = [value for value in vars(buffer).values() if isinstance(value, torch.Tensor)]
    tensors += [buffer.frames.frames, buffer.frames.count]
    return sum(t.numel() * t.element_size() for t in tensors)


def replay_memory(capacity: int) -> None:
    print(f"replay memory (capacity {capacity:,} transitions allocated, 8 env rows; obs vectors hold state + full state)")
    print(f"  {'layout':<33} {'bytes/transition':>17} {'raw frames+vectors':>19} {'ratio':>6} {'transitions/GiB':>16}")
    for name, frame, state, full, act_dim in LAYOUTS:
        buffer = ReplayBuffer(8, capacity, state + full, act_dim, frame_shape=frame)
        per = buffer_bytes(buffer) / capacity
        raw_frames = int(np.prod(frame))
        vectors = per - buffer.frames.frames.numel() / capacity  # everything but the frames, per transition
        print(f"  {name:<33} {per:>17,.0f} {raw_frames + vectors:>19,.0f} {per / (raw_frames + vectors):>6.3f} "
              f"{2 ** 30 / per:>16,.0f}")


def steps_per_second(step, steps: int) -> float:
    start = time.perf_counter()
    for _ in range(steps):
        step()
    return steps / (time.perf_counter() - start)


def rendering_speed(steps: int) -> None:
    from ogpo.envs.registry import get_task
    from ogpo.video import prepare_rendering

    print(f"env steps/s with one frame per step ({steps} steps, random actions)")
    rng = np.random.default_rng(0)
    lift = get_task("lift")
    prepare_rendering(lift)
    for size in (84, 96):
        env = lift.make_render_env()
        env.reset(seed=0)

        def robosuite_step(env=env, size=size):
            _, _, terminated, _, _ = env.step(rng.uniform(-1, 1, 7).astype(np.float32))
            env.camera_image("agentview", size)
            if terminated:
                env.reset(seed=1)

        print(f"  lift, agentview {size}x{size}: {steps_per_second(robosuite_step, steps):7.1f}")
        env.close()
    plain = lift.make_env()
    plain.reset(seed=0)
    print(f"  lift, no rendering:          {steps_per_second(lambda: plain.step(rng.uniform(-1, 1, 7).astype(np.float32)), steps):7.1f}")
    plain.close()

    import gymnasium

    from ogpo.envs.pusht import _import_gym_pusht

    _import_gym_pusht()
    pusht = gymnasium.make("gym_pusht/PushT-v0", obs_type="state", render_mode="rgb_array", visualization_width=96,
                           visualization_height=96, disable_env_checker=True)
    pusht.reset(seed=0)

    def pusht_step(render: bool):
        _, _, terminated, _, _ = pusht.step(rng.uniform(0, 512, 2))
        if render:
            pusht.render()
        if terminated:
            pusht.reset(seed=1)

    print(f"  pusht, 96x96 drawing:        {steps_per_second(lambda: pusht_step(True), steps):7.1f}")
    print(f"  pusht, no drawing:           {steps_per_second(lambda: pusht_step(False), steps):7.1f}")
    pusht.close()


def median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


def encoder_cost(repeats: int) -> None:
    print(f"encoder cost (batch 256, median of {repeats})")
    for frame in ((1, 84, 84, 3), (1, 96, 96, 3), (2, 96, 96, 3)):
        encoder = ImpalaEncoder(frame)
        frames = torch.randint(0, 256, (256, *frame), dtype=torch.uint8)

        def forward_backward():
            encoder.zero_grad()
            encoder(random_shift(frames)).sum().backward()

        with torch.no_grad():
            forward = median_ms(lambda: encoder(frames), repeats)
        print(f"  {str(frame):<16} forward {forward:7.1f} ms | shift+forward+backward {median_ms(forward_backward, repeats):7.1f} ms "
              f"| shift alone {median_ms(lambda: random_shift(frames), repeats):5.1f} ms")


def image_replay(task, rows: int, steps: int, seed: int = 0) -> ReplayBuffer:
    """Random transitions with random uint8 frames; episodes end w.p. 1/50 per step, half of them successful."""
    gen = torch.Generator().manual_seed(seed)
    replay = ReplayBuffer(rows, rows * steps, task.obs_dim, task.act_dim, frame_shape=task.frame_shape)
    ids = torch.arange(rows)

    def frames() -> torch.Tensor:
        return torch.randint(0, 256, (rows, *task.frame_shape), generator=gen, dtype=torch.uint8)

    for _ in range(steps):
        terminated = torch.rand(rows, generator=gen) < 1 / 50
        replay.add(ids, torch.randn(rows, task.obs_dim, generator=gen), torch.rand(rows, task.act_dim, generator=gen) * 2 - 1,
                   -torch.ones(rows), terminated, torch.zeros_like(terminated), torch.randn(rows, task.obs_dim, generator=gen),
                   terminated & (torch.rand(rows, generator=gen) < 0.5), frames(), frames())
    return replay


def learner_cost(repeats: int, task_name: str = "lift-image") -> None:
    """OGPO+'s critic and actor updates and acting at the cpu preset on an image task, per env step, with the
    critics' own encoder and with the privileged full-state critic."""
    from ogpo.algos import make_algorithm
    from ogpo.config import build_config
    from ogpo.envs.registry import get_task
    from ogpo.policies import task_policy

    task = get_task(task_name)
    print(f"learner cost per env step, ogpo+ at the cpu preset on {task_name} (frames {task.frame_shape}, median of "
          f"{repeats})")
    for critic_obs in ("image", "full_state"):
        cfg = build_config("cpu", task=task_name, algo="ogpo+", overrides={"critic.obs": critic_obs})
        torch.manual_seed(0)
        algo = make_algorithm(task_policy(task, cfg.policy), cfg)
        replay = image_replay(task, rows=8, steps=200)
        obs, frames = replay.sample_states(cfg.train.num_envs)
        critic = median_ms(lambda: algo.update_critic(replay), repeats)
        actor = median_ms(lambda: algo.update_actor(replay), repeats)
        act = median_ms(lambda: algo.act(obs, "sde", frames=frames), repeats)
        t = cfg.train
        per_step = t.utd * (critic + actor) + act / (t.num_envs * cfg.policy.horizon)
        print(f"  critic.obs {critic_obs:<11} critic update {critic:8.1f} ms | actor update {actor:8.1f} ms | acting "
              f"{act:6.1f} ms | {per_step:8.1f} ms per env step")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--capacity", type=int, default=10_000, help="replay capacity allocated per layout (memory!)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), load average {os.getloadavg()[0]:.1f}")
    replay_memory(args.capacity)
    encoder_cost(args.repeats)
    learner_cost(max(3, args.repeats // 3))
    rendering_speed(args.steps)


if __name__ == "__main__":
    main()
