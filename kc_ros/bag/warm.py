"""
``kc_bag warm``: compile the pipeline's kernels once, into numba's cache.

The kernels (``@njit(cache=True)``, `kc_ros.core._kernels` and the other ``*_kernels``
modules) are compiled on first use, seconds each, and cached on disk: in the package's
``__pycache__`` when it is writable, else in numba's user cache, or in ``NUMBA_CACHE_DIR``
(tools/env.sh sets it to a folder of the virtual environment). This verb runs every method
(kcp, kc, ekf, raw), causal, with a lag and zero-lag, with and without outlier reweighting, on two
tiny models (the 2D four-bar, a 3D chain of two bodies of five markers), the labelling of
its clouds (``input.labelling`` repair and full) on the chain, and ``kc_bag process`` on a
tiny four-bar bag, so that the first ``kc_bag process`` and the node's
first frame load the kernels instead of compiling them. tools/demo.sh runs it; after a
colcon build, run ``kc_bag warm`` once.
"""

import itertools
from pathlib import Path
import sys
import tempfile
import time

import numpy as np

from kc_ros.core.config_files import config_path
from kc_ros.core.model import load_model
from kc_ros.core.params import load_params
from kc_ros.core.pipeline import Pipeline

METHODS = ('kcp', 'kc', 'ekf', 'raw')


def _trials():
    """(model, t, markers) of the tiny models: the four-bar (2D), a 2-body chain (3D).

    numba compiles a kernel per argument layout too: the four-bar's frames come both
    strided (a slice of 3D points) and contiguous.
    """
    from kc_ros.studies.benchmark import make_fourbar_trial
    from kc_ros.studies.synthetic import chain_model, chain_trial
    truth, markers = make_fourbar_trial('gaussian', 0, duration=0.4)
    fourbar = load_model(config_path('fourbar.yaml'))
    t, chain_markers = chain_trial(duration=0.4, rate=100.0, n_bodies=2, per_body=5)
    planar = np.asarray(markers)[:, :, :2]   # strided, and contiguous as frames decoded
    return [(fourbar, truth.t, planar), (fourbar, truth.t, np.ascontiguousarray(planar)),
            (chain_model(n_bodies=2, per_body=5), t, chain_markers)]


def kernels():
    """The numba dispatchers of the loaded ``kc_ros.core`` modules, by qualified name."""
    out = {}
    for name, module in list(sys.modules.items()):
        if not name.startswith('kc_ros.core') or module is None:
            continue
        for attr, value in vars(module).items():
            if hasattr(value, 'signatures') and hasattr(value, 'stats') and \
                    getattr(value, '__module__', None) == name:
                out[f'{name}.{attr}'] = value
    return out


def warm():
    """
    Run every configuration once; return (seconds, {kernel name: dispatcher}).

    A dispatcher's ``stats.cache_hits`` and ``stats.cache_misses`` count its signatures
    loaded from the cache and compiled (this process).

    Raises
    ------
    KcError
        If a pipeline refuses its configuration (a bug of this list).

    """
    start = time.perf_counter()
    for model, t, markers in _trials():
        for method in METHODS:
            for (lag, zero_lag), threshold in itertools.product(
                    ((0, False), (3, False), (0, True)), (0.0, 0.05)):
                p = load_params(None, overrides={   # fixed noises: no 'auto' search
                    'method': method, 'smoother.lag_frames': lag,
                    'outliers.threshold': threshold,   # 0: the compiled frame path
                    'kalman.measurement_noise': 0.01, 'kalman.process_noise': 30.0})
                Pipeline(model, p, zero_lag=zero_lag).run(t, markers)
    model, t, markers = _trials()[-1]      # labelled clouds (input.labelling), 3D
    rng = np.random.default_rng(0)
    clouds = [m[rng.permutation(len(m))] for m in markers[:12]]
    for mode, frames in (('repair', markers[:12]), ('full', clouds)):
        pipe = Pipeline(model, load_params(None, overrides={'input.labelling': mode}))
        for k in range(len(frames)):
            pipe.push(t[k], frames[k])
    from kc_ros.core.pose_kernels import rigid_poses   # the node's consistent/poses
    rigid_poses(np.eye(4, 3), np.array([[0, 1, 2, 3]]), np.eye(4, 3)[None], np.empty((1, 7)),
                np.zeros(1, bool))
    with tempfile.TemporaryDirectory() as folder:   # the bag tool's own path (batched frames)
        from kc_ros.bag.fourbar import fourbar
        from kc_ros.bag.process import process
        bag = Path(folder) / 'fourbar.mcap'
        fourbar(bag, 'gaussian', duration=0.4)
        for method in METHODS:
            process(bag, Path(folder) / f'{method}.mcap', params=load_params(
                None, overrides={'method': method}), views=True)
    return time.perf_counter() - start, kernels()


def run(args):
    """``kc_bag warm``."""
    seconds, dispatchers = warm()
    hits = sum(sum(d.stats.cache_hits.values()) for d in dispatchers.values())
    misses = sum(sum(d.stats.cache_misses.values()) for d in dispatchers.values())
    print(f'kc_bag warm: {hits + misses} kernel signatures ready in {seconds:.1f} s '
          f'({misses} compiled, {hits} loaded from the cache)')
    return 0
