"""draft"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

GRIP_OPEN, GRIP_CLOSE = 1.0, -1.0
ARM_JOINTS = 7
import os
POSTURE_GAIN = float(os.environ.get('PG', '0.1'))

# The gripper's resting orientation, pointing +y (into the kitchen) with the fingers closing along x: the columns
# are the end-effector site's x, y, z axes in the world (up, +x, +y). Every subtask starts from it.
FORWARD = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    import mujoco

    quat, vel = np.zeros(4), np.zeros(3)
    mujoco.mju_mat2Quat(quat, (target @ current.T).reshape(-1))
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


def clip_norm(vector: np.ndarray, limit: float) -> np.ndarray:
    norm = np.linalg.norm(vector)
    return vector if norm <= limit else vector * (limit / norm)


class ArmController:
    def __init__(self, env):
        import mujoco

        self.mujoco = mujoco
        self.model, self.data = env.unwrapped.model, env.unwrapped.data
        robot = env.unwrapped.robot_env
        self.dt = robot.dt
        self.act_scale = robot.act_rng[:ARM_JOINTS] * self.dt
        self.site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "end_effector")
        self.kp = self.model.actuator_gainprm[:ARM_JOINTS, 0]
        self.response = 1.0 - np.exp(-self.dt * self.kp / self.model.dof_damping[:ARM_JOINTS])
        self.home = robot.init_qpos[:ARM_JOINTS].copy()
        self.low, self.high = robot.robot_pos_bound[:ARM_JOINTS, 0], robot.robot_pos_bound[:ARM_JOINTS, 1]

    @property
    def position(self) -> np.ndarray:
        return self.data.site_xpos[self.site].copy()

    @property
    def rotation(self) -> np.ndarray:
        return self.data.site_xmat[self.site].reshape(3, 3).copy()

    def action(self, position, rotation, grip, max_step=0.04, max_turn=0.15) -> np.ndarray:
        error = np.concatenate([clip_norm(position - self.position, max_step),
                                clip_norm(rotation_error(rotation, self.rotation), max_turn)])
        jac_pos, jac_rot = np.zeros((3, self.model.nv)), np.zeros((3, self.model.nv))
        self.mujoco.mj_jacSite(self.model, self.data, jac_pos, jac_rot, self.site)
        jac = np.vstack([jac_pos, jac_rot])[:, :ARM_JOINTS]  # [6, 7]
        q = self.data.qpos[:ARM_JOINTS]
        margin = 0.15
        free = np.ones(ARM_JOINTS, bool)
        for _ in range(3):
            j = jac * free
            damped = j.T @ np.linalg.inv(j @ j.T + 1e-3 * np.eye(6))  # [7, 6]
            step = damped @ error + (np.eye(ARM_JOINTS) - damped @ j) @ (POSTURE_GAIN * (self.home - q) * free)
            blocked = ((q + step > self.high - margin) & (step > 0)) | ((q + step < self.low + margin) & (step < 0))
            if not (blocked & free).any():
                break
            free &= ~blocked
        step = step * free
        target = step / self.response + self.data.qfrc_bias[:ARM_JOINTS] / self.kp
        arm = target / self.act_scale
        arm /= max(1.0, np.abs(arm).max())
        return np.concatenate([arm, [grip, grip]])
