"""
The package's layers are its folders: the import graph, read with `ast`, respects them.

core (numerics: NumPy, SciPy, numba) < io (files and bags, no ROS graph) < ros (the node,
message conversions, live replay and record) < bag (the kc_bag verbs); studies (the
paper's study, the comparison, the generators) sit on core and io. A module may import
its own layer and those below it, never one above; there are no import circles; the core
imports no ROS package, checked both in the source and in a fresh interpreter.
"""

import ast
from pathlib import Path
import subprocess
import sys

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / 'kc_ros'
# layer -> the layers it may import (its own included)
ALLOWED = {'core': {'core'}, 'io': {'core', 'io'}, 'studies': {'core', 'io', 'studies'},
           'ros': {'core', 'io', 'ros'}, 'bag': {'core', 'io', 'ros', 'studies', 'bag'}}
ROS_PACKAGES = ('rclpy', 'rcl_interfaces', 'builtin_interfaces', 'rosidl_runtime_py',
                'ament_index_python')
MAX_BYTES = 20 * 1024


def modules():
    """Dotted name -> path of every module of the package."""
    out = {}
    for path in sorted(PACKAGE.rglob('*.py')):
        parts = path.relative_to(ROOT).with_suffix('').parts
        if parts[-1] == '__init__':
            parts = parts[:-1]
        out['.'.join(parts)] = path
    return out


def imports(path):
    """The kc_ros modules and the outside modules a module imports (anywhere in it)."""
    ours, outside = set(), set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module] + [f'{node.module}.{a.name}' for a in node.names]
        else:
            continue
        for name in names:
            (ours if name.split('.')[0] == 'kc_ros' else outside).add(name)
    return ours, outside


def layer(module):
    parts = module.split('.')
    return parts[1] if len(parts) > 1 else None


def graph():
    mods = modules()
    edges = {}
    for name, path in mods.items():
        ours, _ = imports(path)
        edges[name] = {m for m in ours if m in mods and m != name}
    return mods, edges


def test_every_module_sits_in_a_layer_folder():
    loose = [m for m in modules() if m != 'kc_ros' and layer(m) not in ALLOWED]
    assert not loose, f'modules outside the layer folders: {loose}'


def test_no_module_imports_a_layer_above_its_own():
    _, edges = graph()
    wrong = [(a, b) for a, targets in edges.items() for b in targets
             if layer(a) in ALLOWED and layer(b) is not None and layer(b) not in ALLOWED[layer(a)]]
    assert not wrong, 'imports from a lower layer to a higher one: ' + ', '.join(
        f'{a} -> {b}' for a, b in wrong)


def test_the_import_graph_has_no_circles():
    _, edges = graph()
    # the package's own __init__ re-exports the core API: it is the root, not a node here
    edges = {a: {b for b in bs if b != 'kc_ros'} for a, bs in edges.items() if a != 'kc_ros'}
    state, cycles = {}, []

    def visit(node, path):
        state[node] = 'open'
        for nxt in sorted(edges.get(node, ())):
            if state.get(nxt) == 'open':
                cycles.append(path[path.index(nxt):] + [nxt] if nxt in path else [node, nxt])
            elif nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = 'done'
    for node in sorted(edges):
        if node not in state:
            visit(node, [node])
    assert not cycles, 'import circles: ' + '; '.join(' -> '.join(c) for c in cycles)


def test_core_imports_no_ros_and_io_no_ros_graph():
    mods = modules()
    bad = []
    for name, path in mods.items():
        _, outside = imports(path)
        tops = {m.split('.')[0] for m in outside}
        if layer(name) == 'core':
            bad += [(name, p) for p in tops if p in ROS_PACKAGES or p.endswith('_msgs')]
        elif layer(name) in ('io', 'studies'):
            # messages may be (de)serialized there (rclpy.serialization), no graph made
            bad += [(name, m) for m in outside if m.split('.')[0] == 'rclpy'
                    and not m.startswith('rclpy.serialization')]
    assert not bad, f'ROS imports below the ros layer: {bad}'


def test_importing_the_core_loads_no_ros_package():
    code = ('import sys, kc_ros.core, kc_ros.core.pipeline, kc_ros.core.stats, '
            'kc_ros.core.params, kc_ros.core.ekf, kc_ros.core.autotune\n'
            'bad = sorted(m for m in sys.modules if m.split(".")[0] in %r '
            'or m.split(".")[0].endswith("_msgs"))\n'
            'print(",".join(bad))' % (ROS_PACKAGES,))
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         cwd=ROOT, check=True)
    assert out.stdout.strip() == '', f'importing kc_ros.core loaded {out.stdout.strip()}'


@pytest.mark.parametrize('name', sorted(modules()))
def test_module_is_under_20_kb(name):
    size = modules()[name].stat().st_size
    assert size <= MAX_BYTES, f'{name}: {size} bytes (split it: one concept per module)'
