"""
``kc_bag warm`` fills numba's cache: a fresh process then compiles no kernel.

Both processes get a new ``NUMBA_CACHE_DIR`` (tools/env.sh points it into the venv); the
counts are numba's own (``dispatcher.stats``: signatures compiled, loaded from the cache).
"""

import json
import os
from pathlib import Path
import re
import subprocess
import sys

import pytest

ROOT = Path(__file__).resolve().parents[2]
# a fresh process: the demo's kc_bag process (its parameters file, a four-bar bag of its
# own), the node's use (a frame at a time) and unlabelled clouds, then what it compiled and
# loaded (numba's counts)
USE = """
import json, sys, tempfile
from pathlib import Path
import numpy as np
from kc_ros.bag.fourbar import fourbar
from kc_ros.bag.process import process
from kc_ros.bag.warm import kernels
from kc_ros import config_path, load_model, load_params, Pipeline
params = load_params('config/kc_node.yaml')
with tempfile.TemporaryDirectory() as folder:
    fourbar(Path(folder) / 'in.mcap', 'sinusoidal', duration=1.0)
    process(Path(folder) / 'in.mcap', Path(folder) / 'out.mcap', params=params)
pipe = Pipeline(load_model(config_path('fourbar.yaml')), params)
for k in range(20):
    a = 0.03 * k
    pipe.step(0.01 * k, np.array([[2 * np.cos(a), 2 * np.sin(a), 0.0], [7.0, 4.0, 0.0]]))
from kc_ros.studies.synthetic import chain_model, chain_trial
t, m = chain_trial(duration=0.1, rate=100.0, n_bodies=2, per_body=5)
labelled = Pipeline(chain_model(n_bodies=2, per_body=5),
                    load_params(None, overrides={'input.labelling': 'full'}))
for k in range(len(t)):     # a cloud in reverse order
    labelled.push(t[k], m[k][::-1].copy())
assert labelled.labeller.reacquisitions > 0
d = kernels()
print(json.dumps({'compiled': {n: sum(k.stats.cache_misses.values()) for n, k in d.items()
                               if k.stats.cache_misses},
                  'loaded': sum(sum(k.stats.cache_hits.values()) for k in d.values())}))
"""


def _run(args, cache):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache),
               PYTHONPATH=os.pathsep.join(p for p in (str(ROOT), os.environ.get('PYTHONPATH'))
                                          if p))
    done = subprocess.run([sys.executable, *args], env=env, capture_output=True, text=True,
                          timeout=600, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    return done.stdout


WARMED = os.environ.get('NUMBA_CACHE_DIR')


@pytest.mark.skipif(not WARMED, reason='NUMBA_CACHE_DIR is not set: tools/env.sh sets it and '
                    'runs kc_bag warm into it once per install (a cold warm takes minutes)')
def test_after_the_set_up_warm_a_fresh_process_compiles_nothing():
    """The demo's process and the node's steps in a fresh process: every kernel loaded."""
    cache = Path(WARMED)
    assert any(cache.rglob('*.nbi')) and any(cache.rglob('*.nbc')), cache
    use = json.loads(_run(['-c', USE], cache).strip().splitlines()[-1])
    assert use['compiled'] == {} and use['loaded'] > 0, use


def test_warm_into_an_empty_cache_compiles(tmp_path):
    """The verb itself, on an empty cache folder: it compiles and writes the cache files."""
    if os.environ.get('KC_SLOW_TESTS') != '1':
        pytest.skip('a cold kc_bag warm takes about 2 minutes: set KC_SLOW_TESTS=1 to run it')
    cache = tmp_path / 'numba'
    said = _run(['-m', 'kc_ros.bag', 'warm'], cache)
    compiled = int(re.search(r'\((\d+) compiled', said).group(1))
    assert compiled > 0, said
    assert any(cache.rglob('*.nbi')) and any(cache.rglob('*.nbc'))
    use = json.loads(_run(['-c', USE], cache).strip().splitlines()[-1])
    assert use['compiled'] == {} and use['loaded'] > 0, use
