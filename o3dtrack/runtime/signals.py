"""Ctrl-C and SIGTERM: raised where the program is, held around work that a signal must not
cut (native threads writing into arrays, a compiled module's import), and never lost."""

import _thread
import signal
import sys
import threading
from contextlib import contextmanager


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the program is, as Ctrl-C is (the command line installs it): the same
    clean-up runs (a tracker's rows stay, a recording is closed), so a service manager's stop
    loses nothing."""


class SignalHold:
    """Ctrl-C and SIGTERM held from :meth:`hold` to :meth:`release`, then acted on (the first
    of them) as they would have been. Holds nest; only the main thread, where handlers can be
    set, holds (elsewhere both calls do nothing)."""

    _held = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self._depth, self._caught, self._previous = 0, [], {}

    def hold(self):
        if threading.current_thread() is not threading.main_thread():
            return
        if self._depth == 0:
            self._caught = []
            self._previous = {s: signal.signal(s, self._catch) for s in self._held}
        self._depth += 1

    def release(self):
        if threading.current_thread() is not threading.main_thread() or self._depth == 0:
            return
        self._depth -= 1
        if self._depth:
            return
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        if self._caught:
            handler = self._previous[self._caught[0]]
            if callable(handler):
                handler(self._caught[0], None)
            elif handler == signal.SIG_DFL:
                signal.raise_signal(self._caught[0])

    def _catch(self, signum, frame):
        self._caught.append(signum)


@contextmanager
def signals_held():
    """Hold Ctrl-C and SIGTERM until the block ends, then act on the first as it would have.

    For native work on other threads that writes into arrays the main thread owns: scipy's
    parallel KD-tree query joins its threads from Python, so a signal raised in that join lets
    the main thread free the arrays while the threads still write into them (a segfault).
    """
    hold = SignalHold()
    hold.hold()
    try:
        yield
    finally:
        hold.release()


class _HeldLoader:
    """A module loader that makes and runs its module with Ctrl-C and SIGTERM held."""

    def __init__(self, loader):
        self._loader = loader

    def __getattr__(self, name):
        return getattr(self._loader, name)

    def create_module(self, spec):
        with signals_held():
            return self._loader.create_module(spec)

    def exec_module(self, module):
        with signals_held():
            self._loader.exec_module(module)


class HeldImports:
    """An import hook under which the packages named, and their submodules, import with Ctrl-C
    and SIGTERM held, the signal acted on once the import is done.

    For compiled dependencies: an interrupt raised inside a pybind11 module's initialisation
    leaves it half made ("initialization failed"), and its teardown at exit then changes the
    process's status or kills it with the signal, whatever the command said."""

    def __init__(self, packages):
        self.packages = frozenset(packages)

    def install(self):
        if self not in sys.meta_path:
            sys.meta_path.insert(0, self)
        return self

    def remove(self):
        if self in sys.meta_path:
            sys.meta_path.remove(self)

    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] not in self.packages:
            return None
        for finder in sys.meta_path:
            find = getattr(finder, "find_spec", None)
            if finder is self or find is None:
                continue
            spec = find(name, path, target)
            if spec is not None:
                if spec.loader is not None:
                    spec.loader = _HeldLoader(spec.loader)
                return spec
        return None


class InterruptsKept:
    """A ``sys.unraisablehook`` under which no Ctrl-C or SIGTERM is lost.

    Python cannot raise an exception out of a weakref callback or a ``__del__``: it prints it and
    drops it. A signal whose handler runs there is lost, and the command runs on; the import
    system's module-lock callback is such a place, so a signal as a command loads can land there.
    This hook delivers such an interrupt to the main thread again, to be raised at its next step
    (or held, where a hold is on), and hands anything else to the hook it replaced."""

    #: How long after the drop the interrupt is sent again, seconds: long enough for the main
    #: thread to have left the callback, and if it has not, the interrupt comes back here.
    resend_s = 0.01

    def __init__(self, previous):
        self.previous = previous

    @classmethod
    def install(cls):
        if not isinstance(sys.unraisablehook, cls):
            sys.unraisablehook = cls(sys.unraisablehook)

    def __call__(self, unraisable):
        kind = unraisable.exc_type
        if not (isinstance(kind, type) and issubclass(kind, KeyboardInterrupt)):
            self.previous(unraisable)
            return
        signum = signal.SIGTERM if issubclass(kind, Terminated) else signal.SIGINT
        # sent from another thread a moment later: sent now, it would be raised in this hook,
        # where it is dropped again
        again = threading.Timer(self.resend_s, _thread.interrupt_main, (signum,))
        again.daemon = True
        try:
            again.start()
        except RuntimeError:  # the interpreter is shutting down: nothing is left to stop
            pass


def stopped(interrupt):
    """The line a command ends with on Ctrl-C or SIGTERM, and its exit status."""
    if isinstance(interrupt, Terminated):
        return "o3dtrack: terminated (SIGTERM)", 143
    return "o3dtrack: interrupted", 130


def interruption(exc):
    """The Ctrl-C or SIGTERM behind an error, or None. A signal that lands while compiled code
    (Numba's dispatcher, a C extension) calls back into Python surfaces as that code's
    SystemError, with the interrupt as its cause."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None
