"""What every hmlfd command shares: one-line errors, argument types, the --json convention."""

import argparse
import json
import signal
import sys

from hmlfd.errors import HmlfdError


class ArgumentParser(argparse.ArgumentParser):
    """argparse with a one-line error (no usage dump) and exit status 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value}")
    return value


def non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be zero or positive, got {value}")
    return value


def non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value >= 0 or value == float("inf"):  # also refuses nan
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


def run(main, argv=None) -> None:
    """Runs main(argv); an HmlfdError becomes one line on stderr and exit status 2."""
    prog = sys.argv[0].rsplit("/", 1)[-1]
    # `kill` stops a command the way Ctrl-C does, so that its finally blocks write what it finished
    # (a shell starts background jobs with SIGINT ignored, which leaves SIGTERM the way to stop them).
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        code = main(argv)
    except HmlfdError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        sys.exit(130)
    sys.exit(code or 0)


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def print_json(obj) -> None:
    """The last line of stdout: one JSON object."""
    sys.stdout.flush()
    print(json.dumps(obj, sort_keys=True))
