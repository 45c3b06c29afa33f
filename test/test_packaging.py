"""package.xml, setup.py and rosdep/kc_ros.yaml name the same dependencies."""

import ast
from pathlib import Path
import re
import xml.etree.ElementTree as ET

import yaml

ROOT = Path(__file__).resolve().parents[1]
DEPENDS = ('depend', 'exec_depend', 'test_depend', 'build_depend')


def package_keys():
    root = ET.parse(ROOT / 'package.xml').getroot()
    return {e.text.strip(): e.tag for e in root if e.tag in DEPENDS}


def setup_requirements():
    """Distribution names of install_requires and of every extra, lower case."""
    tree = ast.parse((ROOT / 'setup.py').read_text())
    call = next(n for n in ast.walk(tree) if isinstance(n, ast.Call)
                and getattr(n.func, 'id', '') == 'setup')
    kw = {k.arg: ast.literal_eval(k.value) for k in call.keywords
          if k.arg in ('install_requires', 'extras_require')}
    specs = kw['install_requires'] + [s for extra in kw['extras_require'].values() for s in extra]
    return {re.match(r'[A-Za-z0-9_.-]+', s).group(0).lower() for s in specs}


def test_pip_keys_are_defined_in_the_rosdep_file():
    """Each *-pip key is a pip install in rosdep/kc_ros.yaml of a package setup.py needs."""
    rules = yaml.safe_load((ROOT / 'rosdep' / 'kc_ros.yaml').read_text())
    pip_keys = {k for k in package_keys() if k.endswith('-pip')}
    assert pip_keys and pip_keys == set(rules)
    required = setup_requirements()
    for key, by_os in rules.items():
        assert {'ubuntu', 'debian'} <= set(by_os), key
        for os_name, rule in by_os.items():
            packages = rule['pip']['packages']
            assert packages and {p.lower() for p in packages} <= required, (key, os_name)


def test_numba_in_both():
    assert package_keys().get('python3-numba') == 'exec_depend'
    assert 'numba' in setup_requirements()


def test_license():
    text = (ROOT / 'LICENSE').read_text()
    assert 'Apache License' in text.splitlines()[1] and 'Version 2.0, January 2004' in text
    assert 'END OF TERMS AND CONDITIONS' in text
    assert ET.parse(ROOT / 'package.xml').getroot().findtext('license') == 'Apache-2.0'
