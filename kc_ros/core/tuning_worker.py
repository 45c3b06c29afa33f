"""
The search of the 'auto' values in a worker process (``background_tuning='process'``).

A search is seconds of NumPy and compiled code on the held frames. In a thread of the live
node it holds the interpreter lock long enough for the node's subscription queue to
overflow; in a process of its own (a `concurrent.futures.ProcessPoolExecutor` of one worker,
the 'forkserver' start method where there is one, else 'spawn': never a fork of a process
with DDS threads) it shares nothing with the stream but a core. The worker gets the model,
the parameters and the held frames (without their tags) and gives back the values chosen,
the very values `Pipeline._choose` gives in place (same code, same inputs). A worker that
fails or dies is a `TuningWorkerError` given to the stream, which reports the held frames
(see `kc_ros.core.pipeline_tuning`); the next search starts a new worker.
"""

from concurrent.futures import ProcessPoolExecutor
import multiprocessing
import threading
from types import MappingProxyType

from kc_ros.core.errors import KcError

_lock = threading.Lock()
_pool = None


class TuningWorkerError(KcError):
    """The worker process of the 'auto' search failed or died."""


def _context():
    methods = multiprocessing.get_all_start_methods()
    return multiprocessing.get_context('forkserver' if 'forkserver' in methods else 'spawn')


def _executor():
    """The worker pool, (re)started when there is none or the last one broke."""
    global _pool
    with _lock:
        if _pool is None or getattr(_pool, '_broken', False):
            _pool = ProcessPoolExecutor(max_workers=1, mp_context=_context())
        return _pool


def _search(cls, model, values, source, base_dir, auto, held):
    """In the worker: the values `cls(model, params)._choose(held)` chooses."""
    from kc_ros.core.params import Params
    pipe = cls(model, Params(MappingProxyType(values), source, base_dir))
    if pipe.auto != auto:   # the same parameters give the same names: a bug if not
        raise TuningWorkerError(f'the worker would choose {pipe.auto}, not {auto}')
    return pipe._choose(held)


def _warm(cls, model, values, source, base_dir):
    """In the worker: import and load the compiled kernels before the first search."""
    from kc_ros.core.params import Params
    cls(model, Params(MappingProxyType(values), source, base_dir)).warm_up()
    return True


def start(pipeline):
    """
    Start the worker now (it imports and loads the kernels meanwhile); return a `Search`.

    The live node calls this at start-up, so that its first search does not wait for a
    fresh interpreter. Failures are those of `submit` (reported when joined).
    """
    p = pipeline.params
    return _submit(_warm, type(pipeline), pipeline.model, dict(p.values), p.source,
                   p.base_dir)


def submit(pipeline, held, result):
    """
    Choose `pipeline`'s 'auto' values on `held` frames in the worker.

    Parameters
    ----------
    pipeline : Pipeline
    held : list of (t, markers, weights, tag)
        Tags stay here (a message header need not pickle).
    result : dict
        Filled by `Search.join`: ``tuned`` (the values) or ``error`` (the exception).

    Returns
    -------
    Search

    """
    p = pipeline.params
    frames = [(t, m, w, None) for t, m, w, _ in held]
    return _submit(_search, type(pipeline), pipeline.model, dict(p.values), p.source,
                   p.base_dir, pipeline.auto, frames, result=result)


def _submit(fn, *args, result=None):
    try:
        future = _executor().submit(fn, *args)
    except Exception as exc:   # a broken or shut-down pool: the next call starts another
        future = exc
    return Search(future, {} if result is None else result)


class Search:
    """A search in the worker: `is_alive` while it runs, `join` fills the result dict."""

    def __init__(self, future, result):
        self._future, self.result = future, result

    def is_alive(self):
        """True while the worker is at it."""
        return not isinstance(self._future, Exception) and not self._future.done()

    def join(self, timeout=None):
        """Wait for the end; ``result['tuned']`` or ``result['error']`` (TuningWorkerError)."""
        if isinstance(self._future, Exception):
            self.result['error'] = TuningWorkerError(
                f"cannot start the worker of the 'auto' search: {self._future!r}")
            return
        try:
            self.result['tuned'] = self._future.result(timeout)
        except TuningWorkerError as exc:
            self.result['error'] = exc
        except Exception as exc:   # the worker died (BrokenProcessPool) or the search failed
            self.result['error'] = TuningWorkerError(
                f"the worker of the 'auto' search failed: {exc!r}")


def shutdown():
    """Stop the worker (a search under way is abandoned); the next search starts another."""
    global _pool
    with _lock:
        pool, _pool = _pool, None
    if pool is None:
        return
    processes = list(getattr(pool, '_processes', {}).values())   # the pool does not kill
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        if process.is_alive():
            process.terminate()
            process.join(5.0)
