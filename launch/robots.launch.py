"""Recorder, trainer and transfer nodes for real robots (no simulator): experiment C's base and arm
driven as ros2_control robots.

    ros2 launch corr_transfer robots.launch.py [robots:=robots_c.yaml]
        [deployment:=robots_c_ros2_control.yaml] [source:=base] [output:=demonstrations]
        [model:=model.safetensors]

Needs a ROS 2 install with the launch system (ros-jazzy-launch-ros) and this package built by
colcon. The robots publish their own states (/base/odom, /grasp_arm/joint_states); the recorder
and trainer use the robot set the model is trained on (`robots`), the transfer node the
deployment file (`deployment`: the same robots with their controllers, the base's cmd_vel topic
and limits), so the arm's joints go to its joint_trajectory_controller, the gripper to its own
controller, and the base is driven by velocity commands.
"""

from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import LifecycleNode, Node
from launch_ros.substitutions import FindPackageShare

from launch import LaunchDescription

PACKAGE = "corr_transfer"
ARGUMENTS = {
    "robots": ("robots_c.yaml", "robot-set file the demonstrations are recorded and trained with"),
    "deployment": ("robots_c_ros2_control.yaml", "transfer_node's robot set: the same robots with controllers"),
    "source": ("base", "the robot transfer_node watches"),
    "output": ("demonstrations", "folder the recorder writes bags into and the trainer reads"),
    "model": ("model.safetensors", "model file the trainer writes"),
    "autostart": ("true", "transfer_node configures and activates itself (false: wait for lifecycle transitions)"),
}


def generate_launch_description():
    config = PathJoinSubstitution([FindPackageShare(PACKAGE), "config"])
    arg = {name: LaunchConfiguration(name) for name in ARGUMENTS}

    def node(executable, extra, lifecycle=False):
        # transfer_node is a lifecycle node: launched as one, a lifecycle manager (or `ros2 lifecycle`) can
        # drive it; with `autostart` (the default) it configures and activates itself.
        kind, where = (LifecycleNode, {"namespace": ""}) if lifecycle else (Node, {})
        return kind(
            package=PACKAGE,
            executable=executable,
            name=executable,
            **where,
            output="screen",
            emulate_tty=True,
            parameters=[PathJoinSubstitution([config, f"{executable}.yaml"]), extra],
        )

    return LaunchDescription(
        [
            *(
                DeclareLaunchArgument(name, default_value=default, description=text)
                for name, (default, text) in ARGUMENTS.items()
            ),
            node("recorder_node", {"robots": arg["robots"], "output": arg["output"]}),
            node("trainer_node", {"robots": arg["robots"], "dataset": arg["output"], "output": arg["model"]}),
            node(
                "transfer_node",
                {
                    "robots": arg["deployment"],
                    "source": arg["source"],
                    "model_topic": "/trainer_node/model",
                    "autostart": arg["autostart"],
                },
                lifecycle=True,
            ),
        ]
    )
