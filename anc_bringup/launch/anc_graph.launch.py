"""Jazzy launch file for full ROS installs: the same graph as `anc launch`.

    ros2 launch anc_bringup anc_graph.launch.py algorithm:=decnet_lms seconds:=60
    ros2 launch anc_bringup anc_graph.launch.py record:=bags/run1     # also anc_record
    ros2 launch anc_bringup anc_graph.launch.py view:=true view_port:=8765  # the live view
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
                                  description='bag directory; empty = no recording'),
            DeclareLaunchArgument('view', default_value='false',
                                  description='true: also the Foxglove live view anc_view'),
            DeclareLaunchArgument('view_port', default_value='8765')]
    record, view = LaunchConfiguration('record'), LaunchConfiguration('view')
    viewing = PythonExpression(["'", view, "'.lower() in ('true', '1')"])
    topics = ['/anc/reference', '/anc/error', '/anc/drive', '/anc/disturbance', '/anc/config',
              '/anc/metrics', '/diagnostics', '/clock']
    derived = ['/anc/view/nr_1s', '/anc/view/nr_total', '/anc/view/emse',
               '/anc/view/drive_rms', '/anc/view/drive_peak', '/anc/view/spectrum']
    recs = [Node(package='anc_bringup', executable='anc_record', name='anc_record',
                 output='screen', condition=IfCondition(PythonExpression(
                     ["'", record, "' != '' and ", negate, viewing])),
                 parameters=[{'output': _typed('record', str), 'topics': t,
                              'wait_for': ['/anc/drive', '/anc/metrics']}])
            for negate, t in (('not ', topics), ('', topics + derived))]
    mon = Node(package='anc_bringup', executable='anc_view', name='anc_view', output='screen',
               condition=IfCondition(viewing),
               parameters=[{'port': _typed('view_port', int),
                            'republish': PythonExpression(["'", record, "' != ''"])}])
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
                                ["2 if '", record, "' else 1"]),
                            # and for the live view's
                            'monitors': PythonExpression(["1 if ", viewing, " else 0"])}])
    # The session ends when the simulator does.
    end = RegisterEventHandler(OnProcessExit(target_action=sim,
                                             on_exit=[EmitEvent(event=Shutdown())]))
    return LaunchDescription(args + [mon, *recs, ctrl, sim, end])
