"""
Counters of a marker stream for /diagnostics, kept by `kc_ros.core.stream.Stream`.

No ROS import: `report` returns the ordered key-values that
`kc_ros.ros.conversions.diagnostics_from_stats` turns into a DiagnosticArray.
"""

import math
import time

import numpy as np

from kc_ros.core.pipeline import DOWNWEIGHTED, RECONSTRUCTED, UNRECOVERABLE

# Drop reasons always listed in /diagnostics (`kc_ros.core.errors.FrameError.reason`)
REASONS = ('point_count', 'fields', 'datatype', 'endianness', 'layout', 'truncated',
           'bad_stamp', 'time', 'stamp_jump', 'stamp_order', 'shape', 'all_missing',
           'calibrating', 'smoother', 'restart', 'internal_error')


def frame_reason(exc):
    """One-word reason of a dropped frame (``FrameError.reason``; 'frame' otherwise)."""
    return getattr(exc, 'reason', None) or 'frame'


class FrameStats:
    """Counters of the stream since it started, published on /diagnostics."""

    def __init__(self):
        self.received = self.published = self.missed = self.restarts = self.changes = 0
        self.stamp_restarts = 0   # runs of jumping stamps that restarted the stream
        self.next_seq = None      # sequence number of the frame about to be pushed
        self.n_ok = self.not_converged = self.iterations_sum = self.downweighted = 0
        self.dropped = dict.fromkeys(REASONS, 0)
        self.last, self._seq, self.reported = None, None, (0, 0)   # (drops, errors) reported
        self.res_max, self.ms_sum, self.ms_max = [0.0] * 3, 0.0, 0.0
        self.window = Window(0)   # the frames since the last report

    def sequence(self, seq):
        """
        Count frames lost in transport or discarded by the full queue: sequence number gaps.

        Neither rclpy nor Fast DDS report the queue's discards. One publisher per topic is
        assumed (a number that goes back restarts the count); None (unsupported) is ignored.

        """
        if seq is not None and self._seq is not None and seq > self._seq:
            self.missed += seq - self._seq - 1
        self._seq = seq if seq is not None else self._seq
        self.next_seq = seq   # for the stamp check of the frame pushed next

    def frame(self, est, ms):
        """Account one processed frame (its `Estimate`, compute time in ms)."""
        res = (est.residual, est.velocity_residual, est.acceleration_residual)
        self.res_max = [max(m, r) if math.isfinite(r) else m for m, r in zip(self.res_max, res)]
        status = est.point_status
        self.last = (res, int(est.iterations), ms, int(np.sum(status == RECONSTRUCTED)),
                     int(np.sum(status == UNRECOVERABLE)))
        self.downweighted += int(np.sum(status == DOWNWEIGHTED))
        self.n_ok, self.iterations_sum = self.n_ok + 1, self.iterations_sum + est.iterations
        self.not_converged += not est.converged
        self.restarts += bool(est.restarted)
        self.ms_sum, self.ms_max = self.ms_sum + ms, max(self.ms_max, ms)
        self.window.frame(bool(est.converged), ms)

    def latency(self, ms):
        """Account a frame's latency (receive time minus its stamp, ms; None: unknown)."""
        if ms is not None:
            self.window.latencies.append(float(ms))

    def report(self, period, min_converged=0.95, max_dropped=0.05):
        """
        Ordered statistics for `diagnostics_from_stats` (level, message, key-values).

        The level judges the frames since the last report (the period): STALE without a
        frame received; ERROR for an internal error, or when frames were processed and none
        converged; WARN when the converged share of the
        estimates is under `min_converged` or the dropped share of the frames received over
        `max_dropped`; else OK.

        """
        n_drop, n_err = sum(self.dropped.values()), self.dropped['internal_error']
        new_drop, new_err = n_drop - self.reported[0], n_err - self.reported[1]
        self.reported = (n_drop, n_err)
        win, self.window = self.window, Window(self.received)
        seconds = max(win.elapsed(), 1e-9)
        received = self.received - win.received_before
        win_n, win_ok = len(win.ms), win.converged
        share = win_ok / win_n if win_n else math.nan
        dropped_share = min(new_drop / received, 1.0) if received else 0.0
        level, message = _level(received, new_drop, new_err, win_n, win_ok, period)
        if level == 'STALE' and not self.received:
            message = 'waiting for markers'
        if level == 'OK' and win_n and share < min_converged:
            level, message = 'WARN', (f'{100 * share:.1f}% of {win_n} frame(s) converged in '
                                      f'the last {seconds:.3g} s (< {100 * min_converged:g}%)')
        elif level == 'OK' and dropped_share > max_dropped:
            level, message = 'WARN', (f'{new_drop} frame(s) dropped in the last {seconds:.3g} s'
                                      f' ({100 * dropped_share:.1f}% > {100 * max_dropped:g}%)')
        stats = {'level': level, 'message': message, 'frames_received': self.received,
                 'frames_published': self.published, 'frames_dropped': n_drop,
                 'frames_missed': self.missed}
        stats.update({'period.seconds': f'{seconds:.3f}',
                      'input_rate_hz': f'{received / seconds:.3f}',
                      'period.frames': received, 'period.estimates': win_n,
                      'period.converged_pct': f'{100 * share:.1f}',
                      'period.dropped': new_drop,
                      'step_ms.mean': _mean(win.ms), 'step_ms.p99': _p99(win.ms),
                      'latency_ms.mean': _mean(win.latencies),
                      'latency_ms.p99': _p99(win.latencies)})
        stats.update({f'dropped.{k}': v for k, v in self.dropped.items()})
        res, its, ms, n_rec, n_unr = self.last or ((math.nan,) * 3, 0, math.nan, 0, 0)
        for i, kind in enumerate(('position', 'velocity', 'acceleration')):
            stats[f'residual.{kind}.last'] = f'{res[i]:.3e}'
            stats[f'residual.{kind}.max'] = f'{self.res_max[i]:.3e}'
        n = max(self.n_ok, 1)
        stats.update({'iterations.last': its, 'iterations.mean': f'{self.iterations_sum / n:.3f}',
                      'not_converged': self.not_converged, 'compute_ms.last': f'{ms:.3f}',
                      'compute_ms.mean': f'{self.ms_sum / n:.3f}',
                      'compute_ms.max': f'{self.ms_max:.3f}', 'points.reconstructed': n_rec,
                      'points.unrecoverable': n_unr,
                      'samples.downweighted': self.downweighted,
                      'smoother_restarts': self.restarts,
                      'parameter_changes': self.changes})
        return stats


class Window:
    """The frames of one /diagnostics period: counts and per-frame times."""

    def __init__(self, received_before, clock=time.monotonic):
        self.clock, self.start = clock, clock()
        self.received_before = received_before   # frames received before the period
        self.converged, self.ms, self.latencies = 0, [], []

    def frame(self, converged, ms):
        self.converged += converged
        self.ms.append(float(ms))

    def elapsed(self):
        return self.clock() - self.start


def _level(received, new_drop, new_err, n_est, n_converged, period):
    """Level and message from the period's counts, before the share limits."""
    if new_err:
        return 'ERROR', (f'{new_drop} frame(s) dropped in the last {period:g} s '
                         f'({new_err} internal)')
    if not received:
        return 'STALE', 'no frame received in the last period'
    if n_est and not n_converged:
        return 'ERROR', f'none of {n_est} frame(s) converged in the last period'
    return 'OK', 'processing'


def _mean(values):
    return f'{np.mean(values):.3f}' if values else 'nan'


def _p99(values):
    return f'{np.percentile(values, 99):.3f}' if values else 'nan'


def tuning_report(pipeline):
    """Key-values of the pipeline's lag and of the 'auto' values it chose, for /diagnostics."""
    lag = 'zero' if pipeline.lag is None else str(pipeline.lag)
    out = {'lag_frames': lag}
    if pipeline.auto:
        out['auto'] = ', '.join(pipeline.auto)
        if pipeline.tuned:
            out['auto.state'] = 'chosen'
        elif pipeline.searching:
            out['auto.state'] = f'choosing ({pipeline.held} frames held)'
        else:
            out['auto.state'] = f'holding frames ({pipeline.held} of {pipeline.tuning_frames})'
    for key, value in pipeline.tuned.items():
        out[f'auto.{key}'] = f'{value:.6g}' if isinstance(value, float) else str(value)
    ekf = pipeline.ekf
    if ekf is not None:
        # How often the filter changed its independent coordinates, had to project its
        # update, or lost the model and restarted from the markers.
        out['ekf.repartitions'] = str(ekf.repartitions)
        out['ekf.projected_updates'] = str(ekf.nearest_frames)
        out['ekf.restarts'] = str(pipeline.ekf_restarts)
        if pipeline.lag != 0:
            out['ekf.smoothing_fallbacks'] = str(pipeline.smoothing_fallbacks)
    return out


def recovery_report(pipeline, stamp_restarts=0):
    """
    Key-values of what the pipeline did to keep the stream sound, for /diagnostics.

    ``resets``: frames whose estimator state was unusable (not finite, absurd) and was
    restarted, plus ``stamp_restarts``, the times the stream restarted because its stamps
    had moved to a new time (`kc_ros.core.stamps.StampGuard`); ``markers.implausible``:
    marker samples treated as missing because no model could place them there;
    ``warm_starts.replaced``: warm starts replaced by the markers' first guess (the last
    frame had not converged, or was far from the markers). With ``input.labelling`` repair
    or full, ``labelling.ghosts``, ``labelling.relabelled``, ``labelling.reacquisitions``
    (`kc_ros.core.labelling.Labeller`).

    """
    out = {'resets': str(pipeline.resets + stamp_restarts),
           'markers.implausible': str(pipeline.implausible_markers),
           'warm_starts.replaced': str(pipeline.warm_starts_replaced)}
    labeller = getattr(pipeline, 'labeller', None)
    if labeller is not None:
        out.update({f'labelling.{k}': str(v) for k, v in labeller.counts().items()})
    return out
