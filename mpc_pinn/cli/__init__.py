"""The ``mpc-pinn`` command line: argument parsing and printing; the work is in ``experiments``.

``parser`` builds the parser, ``commands`` holds one function per subcommand, this module the
entry point.

Importing this module loads neither torch nor PyBullet (``mpc-pinn --help`` stays fast): each
command imports what it needs when it runs.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import sys
import threading
from collections.abc import Iterator, Sequence
from typing import Any

from mpc_pinn.cli.parser import build_parser
from mpc_pinn.errors import Interrupted, MpcPinnError

__all__ = ["build_parser", "main"]


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``mpc-pinn`` console script."""
    import os

    from mpc_pinn.experiments import ONE_THREAD_ENV

    for key, value in ONE_THREAD_ENV.items():  # before any command imports numpy
        os.environ.setdefault(key, value)
    if "MPLBACKEND" not in os.environ:  # the commands write figures to files, never to a window
        import matplotlib

        matplotlib.use("Agg")
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    from tqdm.contrib.logging import logging_redirect_tqdm

    from mpc_pinn.experiments.provenance import recording_command

    command = ["mpc-pinn", *(sys.argv[1:] if argv is None else argv)]
    try:
        # Log lines above the progress bars, not inside them.
        args.command = command
        with logging_redirect_tqdm(), recording_command(command), _interruptible():
            return args.func(args)
    except MpcPinnError as err:
        print(f"mpc-pinn: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:  # before or after the work that saves partial results
        sig = getattr(err, "signal_name", "SIGINT")
        print(f"mpc-pinn: interrupted ({sig})", file=sys.stderr)
        return Interrupted(sig).exit_status


@contextlib.contextmanager
def _interruptible() -> Iterator[None]:
    """Ctrl-C and SIGTERM raise :class:`~mpc_pinn.errors.Interrupted` (naming the signal), so
    that the long commands save what they finished; the handlers are restored after.
    """  # noqa: D205
    if threading.current_thread() is not threading.main_thread():  # signals need the main one
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        # While the partial results are saved: more SIGTERMs are ignored, a second Ctrl-C
        # aborts the save (the user insists).
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        raise Interrupted(signal.Signals(signum).name)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
