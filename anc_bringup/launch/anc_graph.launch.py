"""Jazzy launch file for full ROS installs: the same graph as `anc launch`.

    ros2 launch anc_bringup anc_graph.launch.py algorithm:=decnet_lms seconds:=60
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, RegisterEventHandler
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    args = [DeclareLaunchArgument('algorithm', default_value='c_fxlms'),
            DeclareLaunchArgument('seconds', default_value='60.0'),
            DeclareLaunchArgument('mode', default_value='lockstep'),
            DeclareLaunchArgument('paths', default_value='room'),
            DeclareLaunchArgument('noise', default_value='white')]
    ctrl = Node(package='anc_controller_node', executable='anc_controller',
                name='anc_controller', output='screen',
                parameters=[{'algorithm': LaunchConfiguration('algorithm')}])
    sim = Node(package='anc_sim_node', executable='anc_sim', name='anc_sim', output='screen',
               parameters=[{'seconds': LaunchConfiguration('seconds'),
                            'mode': LaunchConfiguration('mode'),
                            'paths': LaunchConfiguration('paths'),
                            'noise': LaunchConfiguration('noise')}])
    # The session ends when the simulator does.
    end = RegisterEventHandler(OnProcessExit(target_action=sim,
                                             on_exit=[EmitEvent(event=Shutdown())]))
    return LaunchDescription(args + [ctrl, sim, end])
