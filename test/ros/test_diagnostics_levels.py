"""
The levels of the node's /diagnostics with a live node: STALE, OK, WARN, ERROR.

Each level is judged on the frames of the last period (`kc_ros.core.stats.FrameStats.report`):
STALE without frames (and before the first), ERROR when no estimate converged, WARN under
``diagnostics.min_converged`` converged (or over ``diagnostics.max_dropped`` dropped).
Frames that do not converge: markers three times the four-bar's size (every other frame;
about 70 % of the frames converge), or any frame with ``projection.max_iterations`` 1.
"""

import time

import pytest
from std_msgs.msg import Header

from kc_ros.ros.conversions import cloud_from_points
from test_node import clouds, Graph, new_domain, NodeProcess

OK, WARN, ERROR, STALE = b'\x00', b'\x01', b'\x02', b'\x03'
PERIOD = 0.3   # s, diagnostics_period


@pytest.fixture(scope='module')
def live(tmp_path_factory):
    """One node process (diagnostics every PERIOD) and a connected test graph."""
    domain = new_domain()
    proc = NodeProcess(tmp_path_factory.mktemp('levels'), domain, '-p',
                       f'diagnostics_period:={PERIOD}')
    graph = Graph(domain, proc=proc)
    try:
        graph.connect()
        graph.spin_until(lambda: graph.diagnostics, 20.0, 'a first /diagnostics')
        yield graph
    finally:
        graph.close()
        proc.kill()


def now_clouds(markers):
    """Clouds stamped from now on at 100 Hz (the latency is then that of the transport)."""
    return clouds(markers, time.time_ns())


def send_all(graph, frames):
    """Send frames one by one (each until its output); return the time before the first."""
    start = time.time_ns()
    for cloud in frames:
        graph.send(cloud)
    return start


def periods_after(graph, start, n_frames):
    """The /diagnostics after `start` until they count `n_frames` more estimates."""
    graph.diagnostics_after(start, condition=lambda d: sum(
        e['period.estimates'] for e in graph.diagnostics if e['stamp_ns'] > start) >= n_frames)
    return [d for d in graph.diagnostics if d['stamp_ns'] > start]


def test_stale_before_the_first_frame(live):
    first = live.diagnostics[0]
    assert first['level'] == STALE and first['message'] == 'waiting for markers'
    assert first['frames_received'] == 0 and first['input_rate_hz'] == 0


def test_ok_when_frames_converge_then_stale_when_they_stop(live, trial):
    live.reset_stream()
    frames = now_clouds(trial[:40])
    start = send_all(live, frames)
    periods = [d for d in periods_after(live, start, len(frames)) if d['period.estimates']]
    assert periods and all(d['level'] == OK for d in periods), periods
    for d in periods:
        assert d['period.converged_pct'] == 100.0
        assert d['input_rate_hz'] > 0 and d['step_ms.p99'] >= d['step_ms.mean'] > 0
        # stamps run ahead of the wall clock by at most 0.4 s here; DDS on localhost is fast
        assert -500.0 < d['latency_ms.mean'] <= d['latency_ms.p99'] < 5000.0
    assert sum(d['period.frames'] for d in periods) >= len(frames)
    quiet = live.diagnostics_after(condition=lambda d: d['period.frames'] == 0,
                                   timeout=5 * PERIOD + 5)
    assert quiet['level'] == STALE and 'no frame' in quiet['message']
    assert quiet['frames_received'] > 0 and quiet['input_rate_hz'] == 0


def test_warn_when_too_few_converge(live, trial):
    live.reset_stream()
    markers = trial[:80].copy()
    markers[1::2] *= 3.0   # grossly off the model: many of these do not converge
    start = send_all(live, now_clouds(markers))
    periods = [d for d in periods_after(live, start, len(markers)) if d['period.estimates']]
    assert any(d['level'] == WARN for d in periods), periods
    for d in periods:   # each level says what the period's share was
        share = d['period.converged_pct']
        want = ERROR if share == 0 else WARN if share < 95.0 else OK
        assert d['level'] == want, d
        assert d['frames_dropped'] == periods[0]['frames_dropped']   # none dropped


def test_error_when_nothing_converges(live, trial):
    result, = live.set_params({'projection.max_iterations': 1})
    assert result.successful, result.reason
    try:
        frames = now_clouds(trial[:20])
        start = send_all(live, frames)
        periods = [d for d in periods_after(live, start, len(frames)) if d['period.estimates']]
        assert periods and all(d['level'] == ERROR for d in periods), periods
        assert all(d['period.converged_pct'] == 0 and 'converged' in d['message']
                   for d in periods)
    finally:
        assert live.set_params({'projection.max_iterations': 50})[0].successful


def test_warn_when_too_many_dropped(live, trial):
    live.reset_stream()
    before = live.diagnostics_after()['dropped.point_count']
    frames = now_clouds(trial[:20])
    start = send_all(live, frames[:10])
    for cloud in frames[10:12]:   # one point instead of two: dropped (point_count)
        live.publish(cloud_from_points(trial[0, :1], Header(stamp=cloud.header.stamp)))
    send_all(live, frames[12:])
    end = live.diagnostics_after(condition=lambda d: d['dropped.point_count'] >= before + 2)
    periods = [d for d in live.diagnostics
               if start < d['stamp_ns'] <= end['stamp_ns'] and d['period.frames']]
    dropping = [d for d in periods if d['period.dropped']]
    assert dropping and all(d['level'] == WARN and 'dropped' in d['message']
                            for d in dropping)
    for d in dropping:   # 2 of at most 20 frames: over 5 %
        assert d['period.dropped'] / d['period.frames'] > 0.05
    assert all(d['level'] == OK for d in periods if not d['period.dropped'])


def test_stale_under_sim_time_without_a_clock(tmp_path):
    """use_sim_time and no /clock: the node's time stands still, /diagnostics still comes."""
    domain = new_domain()
    proc = NodeProcess(tmp_path, domain, '-p', f'diagnostics_period:={PERIOD}',
                       '-p', 'use_sim_time:=true')
    graph = Graph(domain, proc=proc)
    try:
        graph.connect()
        graph.spin_until(lambda: len(graph.diagnostics) >= 3, 20.0, 'three /diagnostics')
        assert all(d['level'] == STALE for d in graph.diagnostics), graph.diagnostics
        assert all(d['stamp_ns'] == 0 for d in graph.diagnostics)   # ROS time: no /clock yet
    finally:
        graph.close()
        proc.kill()
