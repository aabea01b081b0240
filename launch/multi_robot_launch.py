"""
Launch three simulated robots around one host, tracked by one estimator node.

    ros2 launch uwb_relpose multi_robot_launch.py
    ros2 launch uwb_relpose multi_robot_launch.py rviz:=true
    ros2 launch uwb_relpose multi_robot_launch.py layout:=/path/to/fleet.yaml

The layout file (config/multi_robot.yaml) lists the robots and each robot's tags; every robot's
pose is on <robot>/uwb/pose, the markers of all of them on uwb/markers.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    """Return simulated ranging of N robots, the estimator for all of them, optional rviz."""
    config = os.path.join(get_package_share_directory('uwb_relpose'), 'config')
    args = {
        'layout': os.path.join(config, 'multi_robot.yaml'),
        'sim_params': os.path.join(config, 'sim_ranges.yaml'),
        'estimator_params': os.path.join(config, 'estimator.yaml'),
        'rviz_config': os.path.join(config, 'uwb_relpose.rviz'),
        'rviz': 'false',
    }
    declared = [DeclareLaunchArgument(name, default_value=value,
                                      description=f'{name} (default {value})')
                for name, value in args.items()]
    layout = LaunchConfiguration('layout')
    return LaunchDescription(declared + [
        Node(package='uwb_relpose', executable='sim_ranges', name='sim_ranges',
             parameters=[layout, LaunchConfiguration('sim_params')], output='screen'),
        Node(package='uwb_relpose', executable='estimator', name='estimator',
             parameters=[layout, LaunchConfiguration('estimator_params'),
                         {'publish_tf': True}], output='screen'),
        Node(package='rviz2', executable='rviz2', name='rviz2',
             arguments=['-d', LaunchConfiguration('rviz_config')],
             condition=IfCondition(LaunchConfiguration('rviz'))),
    ])
