"""robosuite's inner control loop for the robomimic tasks, bit-identical and about twice as fast.

robosuite runs MuJoCo at 500 Hz under a 20 Hz policy: each env step is 25 physics substeps, and before each
substep the whole controller stack runs in Python (robot, composite controller, OSC arm and gripper parts, each
looking sites up by name and computing the same Jacobians several times). On `can` that stack was 65% of an env
step (`docs/benchmarks.md#whole-loop`). Between two policy steps the goal is fixed, so a substep's torques depend
only on the simulation state. `install(env)` keeps robosuite's own code for the first substep of every env step
(goal setting, robosuite's proprioceptive histories) and replaces the other 24 with `_Substep`, which computes the
same torques with the same numpy and numba calls, on the controller's own arrays, with the lookups done once per
env step. Trajectories are bit-identical to robosuite's (`tests/test_robomimic.py`); configurations it does not
cover (another controller, an interpolator, full physics) keep robosuite's loop. `OGPO_ROBOSUITE_CONTROLLER=robosuite`
turns it off.
"""
from __future__ import annotations

import os

import numpy as np

CONTROLLER_ENV_VAR = "OGPO_ROBOSUITE_CONTROLLER"


def install(env) -> bool:
    """Use the fast substeps in robosuite env `env` (a `robosuite.make` result) where its configuration allows;
    returns whether it did."""
    choice = os.environ.get(CONTROLLER_ENV_VAR, "fast")
    if choice not in ("fast", "robosuite"):
        raise ValueError(f"{CONTROLLER_ENV_VAR}={choice!r}: use fast (the default) or robosuite")
    if choice == "robosuite" or unsupported_reason(env) is not None:
        return False
    robosuite_pre_action = env._pre_action
    substep = _Substep(env)

    def pre_action(action, policy_step=False):
        if policy_step:
            robosuite_pre_action(action, policy_step)
            substep.prepare()
        else:
            substep()

    pre_action.fast_substeps = True
    env._pre_action = pre_action
    return True


def installed(env) -> bool:
    """Whether `install` replaced `env`'s substeps."""
    return getattr(env._pre_action, "fast_substeps", False)


def unsupported_reason(env) -> str | None:
    """Why `_Substep` would not reproduce `env`'s controllers (None: it would)."""
    from robosuite.controllers.composite.composite_controller import CompositeController
    from robosuite.controllers.parts.arm.osc import OperationalSpaceController
    from robosuite.controllers.parts.gripper.simple_grip import SimpleGripController
    from robosuite.robots.fixed_base_robot import FixedBaseRobot

    if not env.lite_physics:
        return "full physics (lite_physics=False) forwards the simulation inside the controller"
    for robot in env.robots:
        if type(robot) is not FixedBaseRobot or type(robot.composite_controller) is not CompositeController:
            return f"robot {robot.name}: only fixed-base robots with the BASIC composite controller"
        for part, controller in robot.composite_controller.part_controllers.items():
            if type(controller) is OperationalSpaceController:
                if (controller.interpolator_pos is not None or controller.interpolator_ori is not None
                        or controller.num_ref_sites != 1 or controller.input_ref_frame not in ("base", "world")):
                    return f"{part}: OSC with an interpolator, several reference sites or another frame"
            elif type(controller) is SimpleGripController:
                if controller.interpolator is not None:
                    return f"{part}: gripper with an interpolator"
            else:
                return f"{part}: controller {type(controller).__name__}"
    return None


class _Substep:
    """One substep's controller work for every robot of a robosuite env, as robosuite's `Robot.control` does it
    with `policy_step=False`: the same operations, in the same order, writing the same controller attributes. Only
    the lookups differ: site ids and index arrays once per env step instead of by name (and as lists) per substep."""

    def __init__(self, env):
        import mujoco
        from robosuite.utils import control_utils

        self.env, self.mujoco, self.control_utils = env, mujoco, control_utils
        self.parts: list = []

    def prepare(self) -> None:
        """Look up this env step's controllers (robosuite builds new ones at each reset) and their sites."""
        from robosuite.controllers.parts.arm.osc import OperationalSpaceController

        sim = self.env.sim
        self.model, self.data = sim.model._model, sim.data._data
        self.parts = []
        for robot in self.env.robots:
            for part, controller in robot.composite_controller.part_controllers.items():
                if not robot._enabled_parts.get(part, False):
                    continue
                actuators = np.asarray(robot._ref_actuators_indexes_dict[part])
                ctrl_range = (self.model.actuator_ctrlrange[actuators, 0], self.model.actuator_ctrlrange[actuators, 1])
                qpos, qvel = np.asarray(controller.qpos_index), np.asarray(controller.qvel_index)
                if type(controller) is OperationalSpaceController:
                    sites = (sim.model.site_name2id(controller.ref_name),
                             sim.model.site_name2id(f"{controller.naming_prefix}{controller.part_name}_center"))
                    self.parts.append((self._arm, controller, actuators, ctrl_range, qpos, qvel, sites))
                else:  # the gripper's action scaling, constant within an env step
                    scale = np.stack([controller.actuator_min, controller.actuator_max], axis=-1)
                    bias, weight = 0.5 * (scale[:, 1] + scale[:, 0]), 0.5 * (scale[:, 1] - scale[:, 0])
                    self.parts.append((self._gripper, controller, actuators, ctrl_range, qpos, qvel, (bias, weight)))

    def __call__(self) -> None:
        for run, controller, actuators, (low, high), qpos, qvel, sites in self.parts:
            self.data.ctrl[actuators] = np.clip(run(controller, qpos, qvel, *sites), low, high)

    def _site_jacobians(self, site: int) -> tuple[np.ndarray, np.ndarray]:
        jacp, jacr = np.zeros((3, self.model.nv)), np.zeros((3, self.model.nv))
        self.mujoco.mj_jacSite(self.model, self.data, jacp, jacr, site)
        return jacp, jacr

    def _arm(self, c, qpos_index: np.ndarray, qvel_index: np.ndarray, reference: int, center: int) -> np.ndarray:
        """`OperationalSpaceController.run_controller` after `CompositeController.update_state`."""
        data, utils = self.data, self.control_utils
        qvel = data.qvel
        # update_state: the arm's base frame
        c.origin_pos = np.array(data.site_xpos[center])
        c.origin_ori = np.array(data.site_xmat[center].reshape([3, 3]))
        # Controller.update (lite physics: no forward) with its single reference site
        jacp, jacr = self._site_jacobians(reference)
        c.ref_pos[:] = data.site_xpos[reference]
        c.ref_ori_mat[:, :] = data.site_xmat[reference].reshape([3, 3])
        c.ref_pos_vel[:] = np.dot(jacp, qvel)
        c.ref_ori_vel[:] = np.dot(jacr, qvel)
        c.J_pos[:, :] = jacp[:, qvel_index]
        c.J_ori[:, :] = jacr[:, qvel_index]
        c.J_full[:, :] = np.vstack([c.J_pos, c.J_ori])
        c.joint_pos = data.qpos[qpos_index]
        c.joint_vel = qvel[qvel_index]
        mass_matrix = np.ndarray(shape=(self.model.nv, self.model.nv), dtype=np.float64, order="C")
        self.mujoco.mj_fullM(self.model, mass_matrix, data.qM)
        c.mass_matrix = mass_matrix[qvel_index, :][:, qvel_index]
        # run_controller
        if c.input_ref_frame == "base":
            desired_world_pos = c.origin_pos + np.dot(c.origin_ori, c.goal_pos)
            desired_world_ori = np.dot(c.origin_ori, c.goal_ori)
        else:
            desired_world_pos, desired_world_ori = c.goal_pos, c.goal_ori
        ori_error = utils.orientation_error(desired_world_ori, c.ref_ori_mat)
        center_jacp, center_jacr = self._site_jacobians(center)
        vel_pos_error = -(c.ref_pos_vel - np.dot(center_jacp, qvel))
        desired_force = np.multiply(desired_world_pos - c.ref_pos, c.kp[0:3]) + np.multiply(vel_pos_error, c.kd[0:3])
        vel_ori_error = -(c.ref_ori_vel - np.dot(center_jacr, qvel))
        desired_torque = np.multiply(ori_error, c.kp[3:6]) + np.multiply(vel_ori_error, c.kd[3:6])
        lambda_full, lambda_pos, lambda_ori, nullspace_matrix = utils.opspace_matrices(
            c.mass_matrix, c.J_full, c.J_pos, c.J_ori)
        if c.uncoupling:
            decoupled_wrench = np.concatenate([np.dot(lambda_pos, desired_force), np.dot(lambda_ori, desired_torque)])
        else:
            decoupled_wrench = np.dot(lambda_full, np.concatenate([desired_force, desired_torque]))
        c.torques = np.dot(c.J_full.T, decoupled_wrench) + data.qfrc_bias[qvel_index]
        c.torques += utils.nullspace_torques(c.mass_matrix, nullspace_matrix, c.initial_joint, c.joint_pos,
                                             c.joint_vel)
        c.new_update = True
        return c.torques

    def _gripper(self, c, qpos_index: np.ndarray, qvel_index: np.ndarray, bias: np.ndarray,
                 weight: np.ndarray) -> np.ndarray:
        """`SimpleGripController.run_controller`, its action scaling (`bias`, `weight`) computed in `prepare`."""
        c.joint_pos = self.data.qpos[qpos_index]
        c.joint_vel = self.data.qvel[qvel_index]
        c.vels = np.array(c.goal_qvel)
        if c.use_action_scaling:
            c.vels = bias + weight * c.vels
        c.new_update = True
        return c.vels
