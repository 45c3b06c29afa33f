"""
The 'auto' values of a `kc_ros.core.pipeline.Pipeline`: frames held, the search, the release.

While a stream has 'auto' values to choose, `Pipeline.push` holds its frames; once
``tuning.frames`` are in, the values are chosen on them (`kc_ros.core.autotune.choose`), in
place, in a background thread or in a worker process (``background_tuning``,
`kc_ros.core.tuning_worker`), and the held frames are then processed with them, oldest
first.
"""

import collections
import math
import threading
import time

from kc_ros.core import tuning_worker
from kc_ros.core.autotune import choose
from kc_ros.core.errors import FrameError


# Wall time one push (or collect) may spend on held frames after a background search (s).
_RELEASE_BUDGET_S = 0.02


class TuningMixin:
    """The held frames and the search of the 'auto' values (mixed into `Pipeline`)."""

    def collect(self):
        """
        Estimates of held frames once a background search has ended, else [].

        `push` releases them too; this is for a stream that pauses meanwhile (the node
        calls it from a timer). Like `push` in that state, it processes held frames for at
        most _RELEASE_BUDGET_S of wall time a call.
        """
        if self._tuner is not None and not self._tuner.is_alive():
            if not self._finish_search():
                return []
        return self._release_some() if self._releasing else []

    def _start_tuner(self):
        """Choose the 'auto' values in a thread or process; frames go on being held meanwhile."""
        held = list(self._held)
        result = {}
        if self.background_tuning == 'process':   # the worker: kc_ros.core.tuning_worker
            self._tuner, self._tuner_result = tuning_worker.submit(self, held, result), result
            return

        def job():
            try:
                result['tuned'] = self._choose(held)
            except Exception as exc:     # given to the stream's thread when it collects
                result['error'] = exc
        self._tuner = threading.Thread(target=job, name='kc_ros auto tuning', daemon=True)
        self._tuner_result = result
        self._tuner.start()

    def _finish_search(self):
        """
        Use the search's values (waiting for a background one); True if there are any.

        A failing search is a bug: the held frames are reported (late drops), not lost,
        and the stream holds frames for a search again.
        """
        try:
            if self._tuner is not None:
                self._tuner.join()
                result, self._tuner = self._tuner_result, None
                if 'error' in result:
                    raise result['error']
                tuned = result['tuned']
            else:
                tuned = self._choose(list(self._held))
        except Exception as exc:
            self._tuner = None
            for frame in self._held:
                self._late_drops.append((frame[3], FrameError(
                    f"choosing the 'auto' values failed: {exc!r}", 'internal_error')))
            self._held = collections.deque()
            return False
        self._apply_tuned(tuned)
        self._frames.forget_time()
        self._releasing = True
        return True

    def _release_some(self, budget=None):
        """
        Process held frames, oldest first, for at most ``budget`` seconds (None: all).

        The live node's release after a background search: frames keep arriving while the
        held ones catch up, a slice at a time, so that its input queue is served meanwhile.
        """
        budget = _RELEASE_BUDGET_S if budget is None else budget
        start = time.perf_counter()
        out = []
        while self._held:
            frame = self._held.popleft()
            try:
                out += self._advance(*frame)
            except FrameError as exc:
                self._late_drops.append((frame[3], exc))
            if time.perf_counter() - start > budget:
                break
        if not self._held:
            self._releasing = False
            self._tuned_now = True
        return out

    def _release_held(self):
        """Tune (if not yet) on the held frames, then process all of them."""
        if not self._releasing and not self._finish_search():
            return []
        return self._release_some(math.inf)

    def _choose(self, held):
        """The 'auto' values chosen from the held frames (`kc_ros.core.autotune`)."""
        def make(overrides):
            return type(self)(self.model, self.params.replace(dict(overrides, **{
                'smoother.lag_frames': 0, 'outliers.threshold': 0.0})))

        return choose(self.model, self.params, self.auto, held, make)

    def _apply_tuned(self, tuned):
        """Use chosen 'auto' values from now on."""
        self.tuned = tuned
        if 'smoother.cutoff_hz' in tuned:
            self.smoother.set_cutoff(tuned['smoother.cutoff_hz'], tuned['smoother.damping'])
        for name in ('kalman.measurement_noise', 'kalman.process_noise'):
            if name in tuned:
                self._noise[name] = tuned[name]
        self._make_estimator()
