"""Robot sets (robot_set.py) and the robot kinds their robots are (kinds.py: the registry; mobile.py,
joint_space.py: the kinds the package has). Importing the package registers those kinds."""

from corr_transfer.robots.controllers import CONTROLLER_KEYS, GRIPPER_COMMAND, JOINT_TRAJECTORY, Controller
from corr_transfer.robots.joint_space import (
    JOINT_STATE_TYPE,
    JOINT_TRAJECTORY_TYPE,
    MANIPULATOR,
    JointSpaceKind,
    ManipulatorKind,
)
from corr_transfer.robots.kinds import (
    RobotKind,
    RobotSetError,
    known_kinds,
    register_kind,
    robot_kind,
    unregister_kind,
)
from corr_transfer.robots.mobile import (
    BASE_LIMIT_KEYS,
    MOBILE,
    MOBILE_DIMENSIONS,
    ODOMETRY_TYPE,
    PATH_TYPE,
    MobileKind,
)
from corr_transfer.robots.robot_set import Robot, RobotSet, load_robot_set, robot_set_from_dict

__all__ = [
    "BASE_LIMIT_KEYS",
    "CONTROLLER_KEYS",
    "GRIPPER_COMMAND",
    "JOINT_STATE_TYPE",
    "JOINT_TRAJECTORY",
    "JOINT_TRAJECTORY_TYPE",
    "MANIPULATOR",
    "MOBILE",
    "MOBILE_DIMENSIONS",
    "ODOMETRY_TYPE",
    "PATH_TYPE",
    "Controller",
    "JointSpaceKind",
    "ManipulatorKind",
    "MobileKind",
    "Robot",
    "RobotKind",
    "RobotSet",
    "RobotSetError",
    "known_kinds",
    "load_robot_set",
    "register_kind",
    "robot_kind",
    "robot_set_from_dict",
    "unregister_kind",
]
