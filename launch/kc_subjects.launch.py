"""
Start one ``kc_node`` per subject, each in its own namespace.

``ros2 launch kc_ros kc_subjects.launch.py subjects:=s1,s2 models:=a.yaml,b.yaml``
starts ``/s1/kc_node`` (topics ``/s1/markers`` -> ``/s1/consistent/...``) with model
``a.yaml`` and ``/s2/kc_node`` with ``b.yaml``. ``models`` holds one model per subject,
or one for all, or nothing (each node takes the parameters file's model). ``params_file``,
``method``, ``input_type``, ``use_sim_time`` and ``log_level`` apply to every node, as in
``kc_node.launch.py``, which this file includes once per subject.

Or ``subjects_file:=subjects.yaml``, a YAML file that maps each namespace to the
arguments of its node (``model``, ``method``, ``input_type``, ``params_file``; each
optional, the command line's value otherwise); a relative path in it resolves against
the file's folder when a file of that name is there::

    subjects:
      s1: {model: walking5_clusters_calibrated.yaml}
      s2: {model: subject2.yaml, method: kc}
      s3:
"""

from pathlib import Path
import re

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, GroupAction, IncludeLaunchDescription
from launch.actions import OpaqueFunction
from launch.launch_description_sources import PythonLaunchDescriptionSource
from launch.substitutions import LaunchConfiguration

from kc_ros.core.errors import ParamError
from kc_ros.core.yaml_files import load_yaml_file

HERE = Path(__file__).resolve().parent
NODE_LAUNCH = HERE / 'kc_node.launch.py'
PARAMS_FILE = HERE.parent / 'config' / 'kc_node.yaml'
PER_SUBJECT = ('model', 'method', 'input_type', 'params_file')   # settable in subjects_file
COMMON = (
    ('params_file', str(PARAMS_FILE), 'ROS parameters file of every node; empty: none'),
    ('method', '', 'kcp | kc | ekf | raw for every node; empty: the parameters file\'s'),
    ('input_type', '', 'input.type parameter of every node; empty: not passed'),
    ('use_sim_time', 'false', 'true: stamps and timers follow /clock'),
    ('log_level', 'info', 'debug | info | warn | error | fatal'),
)
ARGUMENTS = (
    ('subjects', '', 'comma-separated namespaces, one node each: s1,s2'),
    ('models', '', 'comma-separated model files: one per subject, or one for all; empty: '
     'the parameters file\'s model'),
    ('subjects_file', '', 'YAML file: subjects: {NAMESPACE: {model: ..., method: ...}}'),
) + COMMON
_NAMESPACE = re.compile(r'/?[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*')


def _split(text):
    return [item.strip() for item in text.split(',')] if text.strip() else []


def subjects_from_lists(subjects, models):
    """``s1,s2`` and ``a.yaml,b.yaml`` (or one model, or none) -> {namespace: {'model': ...}}."""
    names, paths = _split(subjects), _split(models)
    if len(paths) not in (0, 1, len(names)):
        raise ParamError(f'models: {len(paths)} model files ({models!r}) for {len(names)} '
                         f'subjects ({subjects!r}): give one per subject, one for all, or none')
    if len(paths) == 1:
        paths = paths * len(names)
    out = {}
    for k, name in enumerate(names):
        if name in out:
            raise ParamError(f'subjects: {name!r} is given twice ({subjects!r})')
        out[name] = {'model': paths[k]} if paths else {}
    return out


def subjects_from_file(path):
    """The ``subjects`` mapping of a subjects file -> {namespace: {argument: value}}."""
    data = load_yaml_file(path, ParamError, 'subjects file')
    if not isinstance(data, dict) or not isinstance(data.get('subjects'), dict):
        raise ParamError(f'{path}: a subjects file is a mapping with a key "subjects" that maps '
                         f'each namespace to its arguments (see kc_subjects.launch.py)')
    out = {}
    for name, entry in data['subjects'].items():
        entry = {} if entry is None else entry
        if not isinstance(entry, dict):
            raise ParamError(f'{path}: subjects: {name}: expected a mapping of arguments '
                             f'({", ".join(PER_SUBJECT)}), got {entry!r}')
        unknown = sorted(set(entry) - set(PER_SUBJECT))
        if unknown:
            raise ParamError(f'{path}: subjects: {name}: unknown argument {unknown[0]!r} '
                             f'(known: {", ".join(PER_SUBJECT)})')
        values = {}
        for key, value in entry.items():
            if not isinstance(value, str):
                raise ParamError(f'{path}: subjects: {name}: {key}: expected a string, '
                                 f'got {value!r}')
            beside = Path(path).resolve().parent / value
            values[key] = str(beside) if key in ('model', 'params_file') and value \
                and beside.is_file() else value
        out[name] = values
    return out


def subject_actions(values):
    """
    One scoped include of kc_node.launch.py per subject.

    Parameters
    ----------
    values : dict
        Launch argument name (`ARGUMENTS`) -> its value, a string.

    """
    if values['subjects_file'] and values['subjects']:
        raise ParamError('subjects and subjects_file: give one of them, not both')
    subjects = subjects_from_file(Path(values['subjects_file']).expanduser()) \
        if values['subjects_file'] else subjects_from_lists(values['subjects'], values['models'])
    if not subjects:
        raise ParamError('subjects: no subject given (subjects:=s1,s2 or subjects_file:=FILE)')
    actions = []
    for name, own in subjects.items():
        if not _NAMESPACE.fullmatch(name):
            raise ParamError(f'subjects: {name!r} is not a valid namespace (letters, digits, '
                             f'underscores and /, not starting with a digit)')
        arguments = dict({key: values[key] for key, _, _ in COMMON}, model='')
        arguments.update(own, namespace=name)
        actions.append(GroupAction(
            [IncludeLaunchDescription(PythonLaunchDescriptionSource(str(NODE_LAUNCH)),
                                      launch_arguments=arguments.items())],
            scoped=True, forwarding=False))
    return actions


def _launch_setup(context):
    return subject_actions({name: LaunchConfiguration(name).perform(context).strip()
                            for name, _, _ in ARGUMENTS})


def generate_launch_description():
    return LaunchDescription(
        [DeclareLaunchArgument(name, default_value=default, description=text,
                               **({'choices': ['true', 'false', 'True', 'False']}
                                  if name == 'use_sim_time' else {}))
         for name, default, text in ARGUMENTS] + [OpaqueFunction(function=_launch_setup)])
