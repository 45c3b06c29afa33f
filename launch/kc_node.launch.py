"""
Start one ``kc_node``: ``ros2 launch kc_ros kc_node.launch.py [NAME:=VALUE ...]``.

Arguments (``ros2 launch kc_ros kc_node.launch.py --show-args`` lists them):

- ``model``: model file; empty (the default) keeps the parameters file's ``model``.
  A relative path resolves as on the command line: against the parameters file's folder,
  then the package config folder, then the working folder.
- ``params_file``: ROS parameters file, ``config/kc_node.yaml`` of this package by
  default (its key ``/**`` matches the node in any namespace); empty: no file.
- ``namespace``: the node's namespace, e.g. ``s1`` (topics ``/s1/markers``,
  ``/s1/consistent/...``; node ``/s1/kc_node``); empty: none.
- ``method``: ``kcp``, ``kc``, ``ekf`` or ``raw``; empty keeps the file's.
- ``input_type``: the ``input.type`` parameter, passed only when not empty.
- ``use_sim_time``: ``true`` or ``false`` (default).
- ``log_level``: ``debug``, ``info`` (default), ``warn``, ``error`` or ``fatal``.

``model``, ``method`` and ``input_type`` are given to the node as ``-p`` overrides after
the parameters file, so they win over it and the file stays the only ``--params-file``
(the folder that relative model paths resolve against). The node validates every value
and exits with status 2 and a one-line reason when one is invalid.
"""

from pathlib import Path

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.descriptions import Parameter

from kc_ros.core.errors import ParamError

# share/kc_ros/launch beside share/kc_ros/config once installed; launch/ beside config/ in
# the source tree
PARAMS_FILE = Path(__file__).resolve().parent.parent / 'config' / 'kc_node.yaml'

ARGUMENTS = (
    ('model', '', 'model file (YAML); empty: the parameters file\'s model'),
    ('params_file', str(PARAMS_FILE), 'ROS parameters file; empty: none (the defaults)'),
    ('namespace', '', 'namespace of the node and its topics, e.g. s1; empty: none'),
    ('method', '', 'kcp | kc | ekf | raw; empty: the parameters file\'s method'),
    ('input_type', '', 'value of the input.type parameter; empty: not passed'),
    ('use_sim_time', 'false', 'true: stamps and timers follow /clock'),
    ('log_level', 'info', 'debug | info | warn | error | fatal'),
)
# launch argument -> node parameter, passed only when the argument is not empty
OPTIONAL_PARAMETERS = {'model': 'model', 'method': 'method', 'input_type': 'input.type'}


def declare_arguments():
    """One `DeclareLaunchArgument` per entry of `ARGUMENTS`."""
    return [DeclareLaunchArgument(name, default_value=default, description=text,
                                  **({'choices': ['true', 'false', 'True', 'False']}
                                     if name == 'use_sim_time' else {}))
            for name, default, text in ARGUMENTS]


def params_file_path(value, what='params_file'):
    """The parameters file as an absolute path, None when `value` is empty."""
    if not value:
        return None
    path = Path(value).expanduser().resolve()
    if not path.is_file():   # launch_ros would only warn and start the node without it
        raise ParamError(f'{what}: {value!r} '
                         f'{"is not a file" if path.exists() else "does not exist"}')
    return path


def kc_node(values):
    """
    The `Node` action of one kc_node.

    Parameters
    ----------
    values : dict
        Launch argument name (`ARGUMENTS`) -> its value, a string.

    """
    parameters = [Parameter('use_sim_time', values['use_sim_time'].lower() == 'true')]
    params_file = params_file_path(values['params_file'])
    if params_file is not None:
        parameters.insert(0, str(params_file))
    parameters += [Parameter(name, values[arg], value_type=str)
                   for arg, name in OPTIONAL_PARAMETERS.items() if values[arg]]
    return Node(package='kc_ros', executable='kc_node', name='kc_node',
                namespace=values['namespace'] or None, parameters=parameters,
                ros_arguments=['--log-level', values['log_level']], output='screen')


def _launch_setup(context):
    return [kc_node({name: LaunchConfiguration(name).perform(context).strip()
                     for name, _, _ in ARGUMENTS})]


def generate_launch_description():
    return LaunchDescription(declare_arguments() + [OpaqueFunction(function=_launch_setup)])
