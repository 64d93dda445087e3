"""Jazzy launch file for full ROS installs: the same graph as `anc launch`.

    ros2 launch anc_bringup anc_graph.launch.py algorithm:=decnet_lms seconds:=60
    ros2 launch anc_bringup anc_graph.launch.py record:=bags/run1     # also anc_record
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, RegisterEventHandler
from launch.conditions import IfCondition
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue


def _typed(name, value_type):
    # Typed, not YAML-guessed: `seconds:=60` is a double, `algorithm:=off` a string.
    return ParameterValue(LaunchConfiguration(name), value_type=value_type)


def generate_launch_description():
    args = [DeclareLaunchArgument('algorithm', default_value='c_fxlms'),
            DeclareLaunchArgument('seconds', default_value='60.0'),
            DeclareLaunchArgument('mode', default_value='lockstep'),
            DeclareLaunchArgument('paths', default_value='room'),
            DeclareLaunchArgument('noise', default_value='white'),
            DeclareLaunchArgument('record', default_value='',
                                  description='bag directory; empty = no recording')]
    recording = IfCondition(PythonExpression(["'", LaunchConfiguration('record'), "' != ''"]))
    rec = Node(package='anc_bringup', executable='anc_record', name='anc_record',
               output='screen', condition=recording,
               parameters=[{'output': _typed('record', str),
                            'wait_for': ['/anc/drive', '/anc/metrics']}])
    ctrl = Node(package='anc_controller_node', executable='anc_controller',
                name='anc_controller', output='screen',
                parameters=[{'algorithm': _typed('algorithm', str)}])
    sim = Node(package='anc_sim_node', executable='anc_sim', name='anc_sim', output='screen',
               parameters=[{'seconds': _typed('seconds', float),
                            'mode': _typed('mode', str),
                            'paths': _typed('paths', str),
                            'noise': _typed('noise', str),
                            # with a recorder, wait for its subscriptions too (no lost frame)
                            'min_subscribers': PythonExpression(
                                ["2 if '", LaunchConfiguration('record'), "' else 1"])}])
    # The session ends when the simulator does.
    end = RegisterEventHandler(OnProcessExit(target_action=sim,
                                             on_exit=[EmitEvent(event=Shutdown())]))
    return LaunchDescription(args + [rec, ctrl, sim, end])
