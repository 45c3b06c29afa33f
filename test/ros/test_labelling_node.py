"""
A live ``kc_node`` with ``input.labelling:=full`` fed unlabelled PointCloud2 messages (any
number of points in any order, ghosts among them, no ``input.marker_names``).

Oracle: `Pipeline.push` on the same clouds with the same parameters (to 1e-9), and the true
labels (the node's outputs are those of the labelled markers once the bodies are found).
The node runs as a subprocess in a ROS_DOMAIN_ID of the block `test_node.new_domain`
reserves.
"""

import numpy as np
import pytest
from std_msgs.msg import Header

from kc_ros import load_params, Pipeline
from kc_ros.core.errors import FrameError
from kc_ros.core.model import save_model
from kc_ros.ros.conversions import cloud_from_points, stamp_from_ns, stamp_to_ns, stamp_to_sec
from kc_ros.studies.synthetic import chain_model, chain_trial

pytestmark = pytest.mark.filterwarnings(
    r'ignore:module .sre_(parse|constants). is deprecated:DeprecationWarning')
OVERRIDES = {'smoother.cutoff_hz': 6.0, 'outliers.threshold': 0.015,
             'labelling.distance_tolerance': 0.005, 'input.labelling': 'full'}


def test_node_labels_unlabelled_clouds(tmp_path):
    from test_node import Graph, new_domain, NodeProcess, PARAMS_FILE, send_and_compare
    from test_node import stream_start
    t, markers = chain_trial(duration=0.3, rate=100.0, noise=0.001, n_bodies=5, per_body=7)
    model = chain_model(5, 7)
    model_file = tmp_path / 'chain.yaml'
    save_model(model, model_file)
    rng = np.random.default_rng(8)
    low, high = markers.min(axis=(0, 1)), markers.max(axis=(0, 1))
    start = stream_start(len(t))
    msgs = []
    for k, m in enumerate(markers):
        pts = np.concatenate([m[:len(m) - k % 2], rng.uniform(low, high, (1 + k % 4, 3))])
        header = Header(stamp=stamp_from_ns(start + k * 10_000_000), frame_id='mocap')
        msgs.append(cloud_from_points(pts[rng.permutation(len(pts))], header))
    params = load_params(PARAMS_FILE, dict(OVERRIDES, model=str(model_file)))
    pipe, expected = Pipeline(model, params), {}
    for msg in msgs:
        points = np.frombuffer(bytes(msg.data), '<f8').reshape(-1, 3)
        try:
            out = pipe.push(stamp_to_sec(msg.header.stamp), points)
        except FrameError:
            continue
        expected[stamp_to_ns(msg.header.stamp)] = out[0]
    assert len(expected) >= len(t) - 2
    domain = new_domain()
    argv = [a for name, value in dict(OVERRIDES, model=str(model_file)).items()
            for a in ('-p', f'{name}:={value}')]
    proc = NodeProcess(tmp_path, domain, *argv)
    graph = Graph(domain, proc=proc)
    try:
        graph.connect()
        keys = send_and_compare(graph, msgs, expected)
        labelled = Pipeline(model, params.replace({'input.labelling': 'off'})).run(t, markers)
        late = keys[5:]
        n = model.n_markers * 3
        row = {k: (k - start) // 10_000_000 for k in late}
        error = max(np.nanmax(np.abs(expected[k].q[:n] - labelled.q[row[k]][:n])) for k in late)
        assert error < 0.01, error     # the clouds miss a marker every other frame
    finally:
        graph.close()
        code, err = proc.stop()
    assert code == 0, err
