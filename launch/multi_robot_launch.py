"""
Launch three simulated robots around one host, tracked by one estimator node.

    ros2 launch uwb_relpose multi_robot_launch.py
    ros2 launch uwb_relpose multi_robot_launch.py rviz:=true
    ros2 launch uwb_relpose multi_robot_launch.py layout:=/path/to/fleet.yaml

The layout file (config/multi_robot.yaml) lists the robots and each robot's tags; every robot's
pose is on <robot>/uwb/pose, the markers of all of them on uwb/markers. sim_ranges and the
estimator are required: when either exits, the launch stops the other and ends. rviz is
optional: with rviz:=true on a machine without rviz2 the launch says so and runs without it.
"""

import os
import shutil

from ament_index_python.packages import (get_package_prefix, get_package_share_directory,
                                         PackageNotFoundError)
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, LogInfo, OpaqueFunction, Shutdown
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

RVIZ2_MISSING = ('WARNING: rviz:=true but rviz2 is not installed, so the nodes run without '
                 'it. Install it with `sudo apt install ros-jazzy-rviz2` (then source '
                 '/opt/ros/jazzy/setup.bash again), or run with rviz:=false.')


def rviz2_executable():
    """Return the rviz2 executable that launch_ros would start, or None if it has none."""
    try:
        prefix = get_package_prefix('rviz2')
    except (PackageNotFoundError, ValueError):
        return None
    # Where launch_ros's Node looks for it: <prefix>/lib/<package>/<executable>.
    return shutil.which('rviz2', path=os.path.join(prefix, 'lib', 'rviz2'))


def rviz(context):
    """Return rviz2 if rviz:=true and it is installed, else a warning (run at launch time)."""
    if not IfCondition(LaunchConfiguration('rviz')).evaluate(context):
        return []
    if rviz2_executable() is None:
        # A Node of a missing package raises inside the launch, which then exits 1 and can
        # leave the nodes started beside it running.
        return [LogInfo(msg=RVIZ2_MISSING)]
    return [Node(package='rviz2', executable='rviz2', name='rviz2',
                 arguments=['-d', LaunchConfiguration('rviz_config')])]


def generate_launch_description():
    """Return simulated ranging of N robots, the estimator for all of them, optional rviz."""
    config = os.path.join(get_package_share_directory('uwb_relpose'), 'config')
    args = {
        'layout': os.path.join(config, 'multi_robot.yaml'),
        'sim_params': os.path.join(config, 'sim_ranges.yaml'),
        'estimator_params': os.path.join(config, 'estimator.yaml'),
        'sim_estimator_params': os.path.join(config, 'sim_estimator.yaml'),
        'rviz_config': os.path.join(config, 'uwb_relpose.rviz'),
        'rviz': 'false',
    }
    declared = [DeclareLaunchArgument(name, default_value=value,
                                      description=f'{name} (default {value})')
                for name, value in args.items()]
    layout = LaunchConfiguration('layout')
    # rviz is decided first: should its check ever raise (e.g. rviz:=maybe), it does so before
    # any node is started. on_exit=Shutdown(): the ROS 2 form of a required node.
    return LaunchDescription(declared + [
        OpaqueFunction(function=rviz),
        Node(package='uwb_relpose', executable='sim_ranges', name='sim_ranges',
             parameters=[layout, LaunchConfiguration('sim_params')], output='screen',
             on_exit=Shutdown(reason='sim_ranges exited')),
        Node(package='uwb_relpose', executable='estimator', name='estimator',
             parameters=[layout, LaunchConfiguration('estimator_params'),
                         LaunchConfiguration('sim_estimator_params'), {'publish_tf': True}],
             output='screen', on_exit=Shutdown(reason='estimator exited')),
    ])
