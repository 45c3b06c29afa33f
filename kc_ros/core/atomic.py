"""
Atomic writes of output files, and the signals that interrupt them.

Every output (bags, model files, figures) is written to a temporary file made by
``tempfile.mkstemp`` in the target's directory (``O_CREAT | O_EXCL``: a random name,
never an existing file nor a symlink followed), named ``.<name>.<pid>.<random>.kc-partial``
so that it is hidden and recognisable; on success it is flushed, ``fsync``'ed and
``os.replace``'d over the target, then the directory is ``fsync``'ed. If anything fails
(an exception, a full disk, a signal) the temporary file is removed and an existing
target is untouched.

Choices:

- A symlink at the target is replaced by the new file (the link itself, as ``mv``
  does); the file it points to is not written through and stays as it was.
- The new file gets the mode a plain ``open`` would give (``0o666`` less the umask).
- A process killed outright (SIGKILL, power loss) cannot clean up: the next write of
  the same target removes that target's temporaries whose recorded pid is no longer
  a running process (and those of this process that it does not hold open, left by
  an earlier process with the same pid). A temporary of a live process (another write
  of the same target under way) is left alone; an age limit is not used, as a slow
  recording may not write for minutes. Names of the form ``.<name>.<pid>.partial``
  (earlier releases) are cleaned up the same way. Pids are this host's: in a directory
  shared with another host, a write there under way could lose its temporary, and then
  fails (the target stays as it was).
- `interrupt_on_signals` makes SIGINT, SIGTERM and SIGHUP raise `Interrupted`
  (a ``KeyboardInterrupt``), so that the ``with`` blocks and ``except BaseException``
  clean-ups of the writers run; the command line exits with ``128 + signal``. A
  signal that arrives while a temporary file is being created or removed is held
  until that step is done; the first signal interrupts, later ones are ignored while
  the clean-up runs.
"""

from contextlib import contextmanager
import errno
import os
from pathlib import Path
import re
import signal
import tempfile
import threading

PARTIAL_SUFFIX = '.kc-partial'
SIGNALS = tuple(getattr(signal, name) for name in ('SIGINT', 'SIGTERM', 'SIGHUP')
                if hasattr(signal, name))
_NAME_BYTES = 120   # of the target's name in a temporary's name (NAME_MAX is 255)


class Interrupted(KeyboardInterrupt):
    """A signal (SIGINT, SIGTERM, SIGHUP) interrupted the work; ``signum`` says which."""

    def __init__(self, signum):
        super().__init__(f'interrupted by {signal.Signals(signum).name}')
        self.signum = signum


class _State:
    held = 0          # depth of critical sections (signals held meanwhile)
    pending = None    # signal number that arrived in one
    raised = False    # an Interrupted was raised: ignore further signals
    installed = False
    own = set()       # temporaries this process holds open


def _handle(signum, frame):
    if _State.raised:
        return
    if _State.held:
        _State.pending = signum
        return
    _State.raised = True
    raise Interrupted(signum)


@contextmanager
def _held():
    """Hold the signals of `interrupt_on_signals` during a step that must not be cut."""
    _State.held += 1
    try:
        yield
    finally:
        _State.held -= 1
        pending = _State.pending
        if not _State.held and pending is not None and _State.installed:
            _State.pending = None
            if not _State.raised:
                _State.raised = True
                raise Interrupted(pending)


@contextmanager
def interrupt_on_signals():
    """
    Within the block, SIGINT, SIGTERM and SIGHUP raise `Interrupted`; restored after.

    A signal ignored when the block is entered (``nohup`` ignores SIGHUP, a shell's
    background job SIGINT) stays ignored. Only in the main thread (elsewhere Python
    cannot set handlers): there it does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {sig: signal.signal(sig, _handle) for sig in SIGNALS
           if signal.getsignal(sig) is not signal.SIG_IGN}
    _State.installed, _State.raised, _State.pending = True, False, None
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        _State.installed, _State.pending = False, None


def _stem(name):
    """The target's name as it appears in its temporaries (cut to fit NAME_MAX)."""
    return os.fsdecode(os.fsencode(name)[:_NAME_BYTES])


def partial_pattern(path):
    """Regex of the names of `path`'s temporaries; group 1 is the writer's pid."""
    stem = re.escape('.' + _stem(Path(path).name) + '.')
    return re.compile(stem + r'(\d+)\.(?:[A-Za-z0-9_]+' + re.escape(PARTIAL_SUFFIX)
                      + r'|partial)')


def _alive(pid):
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, OverflowError):   # gone, or no pid at all
        return False
    except PermissionError:   # a process of another user
        return True
    return True


def remove_stale(path):
    """
    Remove the temporaries of `path` left by a process that no longer runs.

    Returns
    -------
    list of Path
        The files removed.

    """
    path = Path(path)
    pattern, removed = partial_pattern(path), []
    try:
        entries = list(os.scandir(path.parent if str(path.parent) else '.'))
    except OSError:
        return removed
    for entry in entries:
        match = pattern.fullmatch(entry.name)
        if match is None or entry.is_dir(follow_symlinks=False):
            continue
        pid, tmp = int(match.group(1)), Path(os.path.abspath(entry.path))
        if tmp in _State.own or (pid != os.getpid() and _alive(pid)):
            continue
        try:
            tmp.unlink()
        except FileNotFoundError:
            continue
        removed.append(tmp)
    return removed


def _umask():
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def fsync_dir(directory):
    """``fsync`` a directory (its entries: a rename in it); not supported there: skipped."""
    try:
        fd = os.open(directory, os.O_RDONLY | getattr(os, 'O_DIRECTORY', 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EBADF):
            raise
    finally:
        os.close(fd)


class AtomicFile:
    """
    A file written to a temporary beside ``path`` and put in place by `commit`.

    ``mode`` is ``'wb'`` or ``'w'`` (text, with ``encoding``). With ``overwrite``
    False an existing ``path`` (also a symlink, even dangling) raises
    ``FileExistsError``, here and again at `commit`. `abort` (or leaving a ``with``
    block by an exception) removes the temporary; ``path`` is then untouched.
    The open file is ``file``; errors are ``OSError`` (the caller names its input).

    """

    def __init__(self, path, mode='wb', encoding=None, *, overwrite=True):
        if mode not in ('w', 'wb'):
            raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
        self.path, self._overwrite = Path(path), overwrite
        self._check_target()
        remove_stale(self.path)
        directory = str(self.path.parent) or '.'
        self.file = self.tmp = None
        self._done = False
        try:
            with _held():   # a signal in here would leave a temporary nobody knows of
                fd, name = tempfile.mkstemp(prefix=f'.{_stem(self.path.name)}.{os.getpid()}.',
                                            suffix=PARTIAL_SUFFIX, dir=directory)
                self.tmp = Path(os.path.abspath(name))
                _State.own.add(self.tmp)
                try:
                    os.fchmod(fd, 0o666 & ~_umask())
                    self.file = os.fdopen(fd, mode, encoding=encoding if mode == 'w' else None)
                except BaseException:
                    if self.file is None:
                        os.close(fd)
                    raise
        except BaseException:   # also the signal held above, raised on leaving it
            if self.tmp is not None:
                self.abort()
            raise

    def _check_target(self):
        if not self._overwrite and os.path.lexists(self.path):
            raise FileExistsError(errno.EEXIST, 'file exists', str(self.path))

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.commit()
        else:
            self.abort()
        return False

    def commit(self):
        """Flush, ``fsync``, close and rename the temporary onto ``path``; abort if that fails."""
        try:
            self.file.flush()
            os.fsync(self.file.fileno())
            self.file.close()
            self._check_target()
            os.replace(self.tmp, self.path)
        except BaseException:
            self.abort()
            raise
        self._done = True
        _State.own.discard(self.tmp)
        fsync_dir(str(self.path.parent) or '.')

    def abort(self):
        """Close and remove the temporary; ``path`` is not touched. No-op once committed."""
        if self._done:
            return
        with _held():
            try:
                if self.file is not None and not self.file.closed:
                    try:
                        self.file.close()
                    except OSError:   # e.g. ENOSPC flushing the buffer: being discarded
                        pass
            finally:
                self.tmp.unlink(missing_ok=True)
                _State.own.discard(self.tmp)


@contextmanager
def atomic_write(path, mode='w', encoding='utf-8', overwrite=True):
    """``with atomic_write(path) as f: f.write(...)``: `AtomicFile` as a context."""
    with AtomicFile(path, mode, encoding, overwrite=overwrite) as out:
        yield out.file


def write_text(path, text, encoding='utf-8', overwrite=True):
    """Write `text` to `path` atomically (`AtomicFile`)."""
    with atomic_write(path, 'w', encoding, overwrite) as f:
        f.write(text)


def write_bytes(path, data, overwrite=True):
    """Write `data` to `path` atomically (`AtomicFile`)."""
    with atomic_write(path, 'wb', None, overwrite) as f:
        f.write(data)


def save_figure(fig, path, **kwargs):
    """
    ``fig.savefig(..., **kwargs)`` to `path` atomically (a Matplotlib figure).

    The format is the suffix of `path`, as ``savefig`` takes it from a file name
    (none: Matplotlib's default, PNG); an existing file is left as it was if saving
    fails.
    """
    path = Path(path)
    with atomic_write(path, 'wb', None) as f:
        fig.savefig(f, format=path.suffix[1:].lower() or None, **kwargs)
