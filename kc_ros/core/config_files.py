"""
Where config files are found: the shipped config folders, and paths relative to a file.

`kc_ros.core.params` resolves the ``model`` parameter with `resolve_config_path`; the bag
tool and the studies find shipped files with `config_path`.
"""

import os
from pathlib import Path
import sys

from kc_ros.core.errors import ParamError
from kc_ros.core.yaml_files import short_repr as _show


def config_dirs():
    """Folders searched for shipped config files: the source tree, then the installed share."""
    dirs = [Path(__file__).resolve().parents[2] / 'config']
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) + [sys.prefix]:
        if prefix:
            dirs.append(Path(prefix) / 'share' / 'kc_ros' / 'config')
    return [d for d in dirs if d.is_dir()]


def config_path(name):
    """Path of a shipped config file (e.g. 'fourbar.yaml')."""
    return resolve_config_path(name, None, 'config file')


def resolve_config_path(name, base_dir, what):
    """Resolve `name` against base_dir, the package config folders and the working folder."""
    try:
        p = Path(name).expanduser()
        if p.is_absolute():
            if p.is_file():
                return p
            raise ParamError(f'{what}: {_show(str(p))[1:-1]} '
                             f'{"is not a file" if p.exists() else "does not exist"}')
        tried = ([base_dir] if base_dir else []) + config_dirs() + [Path.cwd()]
        for d in tried:
            if (d / p).is_file():
                return d / p
    except (OSError, ValueError, RuntimeError) as exc:
        # a name too long for the system, with a NUL, or ~user of no such user
        why = getattr(exc, 'strerror', None) or type(exc).__name__
        raise ParamError(f'{what}: {_show(name)} is not a usable path ({why})') from None
    raise ParamError(f'{what}: {_show(name)} not found (looked in '
                     f'{", ".join(map(str, tried))})')
