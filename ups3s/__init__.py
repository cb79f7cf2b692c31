"""ups3s: the command line of the ups3s toolkit (``ups3s.cli``), the top layer.

Layers, each importing only the ones below it:

    ups3s        the command line (this package)
    experiments  studies: the paper's experiment, the robustness study
    tuning       gain tuning (gradient-based, robust, baselines)
    ups3s_jax    the library: plant, controllers, rollout, metrics, sweeps, file I/O
"""


def run() -> int:
    """The console entry point (``ups3s``; ``python -m ups3s``): :func:`ups3s.cli.main`, with
    Ctrl-C held back while Python imports NumPy, JAX and the command line.

    A SIGINT that lands inside an extension module's initialisation can abort the interpreter
    (exit -6) or print a traceback from the import machinery, before any handler of ours runs.
    So SIGINT is blocked for the imports and unblocked inside ``main``'s reach: a Ctrl-C pressed
    meanwhile is delivered then, and ends as every other one does (one line, exit status 130).
    """
    import signal
    import sys

    can_block = hasattr(signal, "pthread_sigmask")
    if can_block:
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        import jax  # noqa: F401 - the slow, interrupt-sensitive imports, done while blocked
        import numpy  # noqa: F401

        from .cli import interrupted_message, main
    except BaseException:
        if can_block:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
        raise
    try:
        if can_block:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # a pending one lands here
        return main()
    except KeyboardInterrupt:
        sys.stderr.write(interrupted_message())
        return 130
