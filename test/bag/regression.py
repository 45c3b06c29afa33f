"""
Recorded outputs of ``kc_bag process``: the numbers a restructuring must not change.

`CASES` are bag-tool runs (the four-bar benchmark bag with kcp, kc, ekf, a fixed lag,
zero-lag and auto values; both measured walks with kcp and ekf). `outputs` runs one
through ``kc_bag`` (its command-line entry, the one stable interface) and reads the
output bag back with the independent decoder of mcap-ros2-support, as arrays.

Recording (only when a numerical result is meant to change, with the reason in the
commit)::

    python test/bag/regression.py          # writes test/bag/data/regression.npz

"""

from pathlib import Path
import sys
import tempfile

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT.parent / 'shared' / 'data'
CONFIG = ROOT / 'config'
RECORDED = Path(__file__).resolve().parent / 'data' / 'regression.npz'

# name -> (source, model file for import, parameters file, extra kc_bag process arguments)
FOURBAR = ('fourbar', None, 'kc_node.yaml')
GAIT = (DATA / 'opensim_gait2392_subject01_walk1.trc', 'gait2392_lower_calibrated.yaml',
        'gait2392_node.yaml')
C3D = (DATA / 'c3dorg_Sample01_Eb015pr.c3d', 'c3d_sample01_clusters_calibrated.yaml',
       'c3d_sample01_node.yaml')
CASES = {
    'fourbar_kcp': (*FOURBAR, []),
    'fourbar_kc': (*FOURBAR, ['-p', 'method:=kc']),
    'fourbar_ekf': (*FOURBAR, ['-p', 'method:=ekf']),
    'fourbar_ekf_lag5': (*FOURBAR, ['-p', 'method:=ekf', '-p', 'smoother.lag_frames:=5']),
    'fourbar_kcp_lag5': (*FOURBAR, ['-p', 'smoother.lag_frames:=5']),
    'fourbar_ekf_zero_lag': (*FOURBAR, ['-p', 'method:=ekf', '--zero-lag']),
    'fourbar_kcp_zero_lag': (*FOURBAR, ['--zero-lag']),
    'fourbar_kcp_auto': (*FOURBAR, ['-p', 'smoother.cutoff_hz:=auto']),
    'gait2392_kcp': (*GAIT, []),
    'gait2392_ekf': (*GAIT, ['-p', 'method:=ekf']),
    'c3d_kcp': (*C3D, []),
    'c3d_ekf_lag5': (*C3D, ['-p', 'method:=ekf', '-p', 'smoother.lag_frames:=5']),
}
CLOUDS = ('/consistent/markers', '/consistent/velocities', '/consistent/accelerations')


def needs_data(name):
    """The measured file a case reads, if it is absent (else None)."""
    source = CASES[name][0]
    return None if source == 'fourbar' or Path(source).is_file() else Path(source)


def _input_bag(source, model, folder):
    from kc_ros.bag import main
    path = Path(folder) / 'in.mcap'
    if source == 'fourbar':
        argv = ['fourbar', path, '--noise', 'gaussian', '--seed', '3']
    else:
        argv = ['import', source, path, '--model', CONFIG / model]
    if main([str(a) for a in argv]) != 0:
        raise RuntimeError(f'kc_bag {" ".join(map(str, argv))} failed')
    return path


def _cloud(msg):
    raw = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.width, msg.point_step)
    xyz = raw[:, :24].copy().view('<f8').reshape(msg.width, 3)
    status = raw[:, 24].copy() if msg.point_step == 32 else np.zeros(msg.width, np.uint8)
    return xyz, status


def outputs(name, folder=None):
    """
    The output arrays of one case, by key (``topic:field``), read back by mcap_ros2.

    Parameters
    ----------
    name : str
        A key of `CASES`.
    folder : str or Path, optional
        Where to write the bags (a temporary folder by default).

    """
    from kc_ros.bag import main
    source, model, params, extra = CASES[name]
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(folder or tmp)
        raw, out = _input_bag(source, model, folder), folder / 'out.mcap'
        argv = ['process', raw, out, '--params', CONFIG / params, '--no-progress', *extra]
        if main([str(a) for a in argv]) not in (0, 1):
            raise RuntimeError(f'kc_bag {" ".join(map(str, argv))} failed')
        per_topic = {}
        with open(out, 'rb') as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for _, channel, message, msg in reader.iter_decoded_messages(
                    topics=[*CLOUDS, '/consistent/coordinates', '/joint_states']):
                per_topic.setdefault(channel.topic, []).append((msg, message.log_time))
    arrays = {}
    for topic, items in per_topic.items():
        msgs = [m for m, _ in items]
        arrays[f'{topic}:stamp_ns'] = np.array(
            [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs], np.int64)
        arrays[f'{topic}:log_ns'] = np.array([t for _, t in items], np.int64)
        if topic in CLOUDS:
            xyz, status = zip(*map(_cloud, msgs))
            arrays[f'{topic}:xyz'] = np.array(xyz)
            arrays[f'{topic}:status'] = np.array(status)
        elif topic == '/consistent/coordinates':
            for key in ('positions', 'velocities', 'accelerations'):
                arrays[f'{topic}:{key}'] = np.array([list(getattr(m.points[0], key))
                                                     for m in msgs])
        else:
            for key in ('position', 'velocity'):
                arrays[f'{topic}:{key}'] = np.array([list(getattr(m, key)) for m in msgs])
    return arrays


def recorded(name):
    """The recorded arrays of one case (keys as `outputs`)."""
    with np.load(RECORDED) as data:
        prefix = name + '/'
        return {k[len(prefix):]: data[k] for k in data.files if k.startswith(prefix)}


def record():
    """Run every case and write `RECORDED`."""
    everything = {}
    for name in CASES:
        missing = needs_data(name)
        if missing:
            sys.exit(f'{missing}: not found; every case is needed to record')
        for key, value in outputs(name).items():
            everything[f'{name}/{key}'] = value
        print(f'{name}: {len(everything)} arrays so far', flush=True)
    RECORDED.parent.mkdir(exist_ok=True)
    np.savez_compressed(RECORDED, **everything)
    print(f'{RECORDED}: {RECORDED.stat().st_size} bytes')


if __name__ == '__main__':
    sys.path.insert(0, str(ROOT))
    record()
