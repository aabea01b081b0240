"""
Launch sim_ranges and estimator with the default layout; every file can be overridden.

    ros2 launch uwb_relpose demo_launch.py
    ros2 launch uwb_relpose demo_launch.py layout:=/path/to/layout.yaml namespace:=robot2

Three robots and one estimator: multi_robot_launch.py (or layout:=.../multi_robot.yaml here).
Both nodes are required: when either exits, the launch stops the other and ends.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    """Return the demo: simulated ranging and the estimator, in one namespace."""
    config = os.path.join(get_package_share_directory('uwb_relpose'), 'config')
    # The params files are keyed /**/<node> (the layout /**), so they apply in any namespace.
    args = {
        'layout': os.path.join(config, 'layout.yaml'),
        'sim_params': os.path.join(config, 'sim_ranges.yaml'),
        'estimator_params': os.path.join(config, 'estimator.yaml'),
        'sim_estimator_params': os.path.join(config, 'sim_estimator.yaml'),
        'namespace': '',
    }
    declared = [DeclareLaunchArgument(name, default_value=value,
                                      description=f'{name} (default {value or "none"})')
                for name, value in args.items()]
    ns = LaunchConfiguration('namespace')
    layout = LaunchConfiguration('layout')
    # on_exit=Shutdown(): the ROS 2 form of a required node (ROS 1 required="true").
    return LaunchDescription(declared + [
        Node(package='uwb_relpose', executable='sim_ranges', name='sim_ranges', namespace=ns,
             parameters=[layout, LaunchConfiguration('sim_params')], output='screen',
             on_exit=Shutdown(reason='sim_ranges exited')),
        Node(package='uwb_relpose', executable='estimator', name='estimator', namespace=ns,
             parameters=[layout, LaunchConfiguration('estimator_params'),
                         LaunchConfiguration('sim_estimator_params')], output='screen',
             on_exit=Shutdown(reason='estimator exited')),
    ])
