"""The whole loop in simulation: bridge, recorder, trainer and transfer nodes (experiment C).

    ros2 launch corr_transfer loop.launch.py [experiment:=C] [robots:=robots_c.yaml] [source:=base]
        [output:=demonstrations] [model:=model.safetensors] [use_sim_time:=false]

Needs a ROS 2 install with the launch system (ros-jazzy-launch-ros) and this package built by
colcon. Each node takes its parameter file from the package's config/ folder
(share/corr_transfer/config), then the arguments above. The recorder writes bags into
`output`, the trainer trains on that folder into `model`, and the transfer node follows the
trainer's announcements on /trainer_node/model. Then, as in docs/usage.md:

    ros2 service call /recorder_node/start std_srvs/srv/Trigger
    ros2 service call /bridge_node/play_demo std_srvs/srv/Trigger
    ros2 service call /recorder_node/stop std_srvs/srv/Trigger      # ... a few demonstrations
    ros2 service call /trainer_node/train std_srvs/srv/Trigger
    ros2 service call /transfer_node/reset std_srvs/srv/Trigger
    ros2 service call /transfer_node/condition std_srvs/srv/Trigger
"""

from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import LifecycleNode, Node
from launch_ros.substitutions import FindPackageShare

from launch import LaunchDescription

PACKAGE = "corr_transfer"
ARGUMENTS = {
    "experiment": ("C", "the simulated experiment (A, B or C)"),
    "robots": ("robots_c.yaml", "robot-set file of the experiment (a bare name is looked up in config/)"),
    "source": ("base", "the robot transfer_node watches"),
    "output": ("demonstrations", "folder the recorder writes bags into and the trainer reads"),
    "model": ("model.safetensors", "model file the trainer writes"),
    "autostart": ("true", "transfer_node configures and activates itself (false: wait for lifecycle transitions)"),
    "use_sim_time": ("false", "true: the bridge publishes /clock and every node runs on it"),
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
            parameters=[
                PathJoinSubstitution([config, f"{executable}.yaml"]),
                {"use_sim_time": arg["use_sim_time"], **extra},
            ],
        )

    return LaunchDescription(
        [
            *(
                DeclareLaunchArgument(name, default_value=default, description=text)
                for name, (default, text) in ARGUMENTS.items()
            ),
            node("bridge_node", {"experiment": arg["experiment"], "publish_clock": arg["use_sim_time"]}),
            node("recorder_node", {"robots": arg["robots"], "output": arg["output"]}),
            node("trainer_node", {"robots": arg["robots"], "dataset": arg["output"], "output": arg["model"]}),
            node(
                "transfer_node",
                {"source": arg["source"], "model_topic": "/trainer_node/model", "autostart": arg["autostart"]},
                lifecycle=True,
            ),
        ]
    )
