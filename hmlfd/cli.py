"""What every hmlfd command shares: one-line errors, argument types, the --json convention."""

import argparse
import json
import os
import signal
import sys
import traceback

from hmlfd.errors import HmlfdError


DEBUG_ENV = "HMLFD_DEBUG"
# the command's name in usage lines and errors when it runs as `hmlfd <command>` (commands.py),
# in place of its script's name
_COMMAND_NAME = {"prog": None}


def set_command_name(prog: str) -> None:
    _COMMAND_NAME["prog"] = prog


class ArgumentParser(argparse.ArgumentParser):
    """argparse with a one-line error (no usage dump), exit status 2, and --debug."""

    def __init__(self, *args, **kwargs):
        if _COMMAND_NAME["prog"]:
            kwargs["prog"] = _COMMAND_NAME["prog"]
        super().__init__(*args, **kwargs)
        self.add_argument("--debug", action="store_true",
                          help=f"on an error, also print the traceback behind its one line (or set {DEBUG_ENV}=1)")

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _number_argument(name: str, cast, kind: str, accepts, wants: str):
    """An argparse type: `cast` of the text, refused in one line unless `accepts(value)`."""
    def parse(text: str):
        try:
            value = cast(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {kind}") from None
        if not accepts(value):
            raise argparse.ArgumentTypeError(f"must be {wants}, got {text}")
        return value

    parse.__name__ = name
    return parse


positive_int = _number_argument("positive_int", int, "an integer", lambda v: v > 0, "a positive integer")
non_negative_int = _number_argument("non_negative_int", int, "an integer", lambda v: v >= 0, "zero or positive")
# the comparisons refuse nan too
non_negative_float = _number_argument("non_negative_float", float, "a number", lambda v: 0 <= v < float("inf"),
                                      "a finite number >= 0")
positive_float = _number_argument("positive_float", float, "a number", lambda v: 0 < v < float("inf"),
                                  "a finite number > 0")


def run(main, argv=None) -> None:
    """Runs main(argv); an HmlfdError becomes one line on stderr and exit status 2 (with --debug
    or HMLFD_DEBUG=1, after the traceback of what caused it)."""
    prog = sys.argv[0].rsplit("/", 1)[-1]
    args = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in args or os.environ.get(DEBUG_ENV, "") not in ("", "0")
    if debug:
        os.environ[DEBUG_ENV] = "1"  # and the commands it starts (the main job's stages)
    # `kill` stops a command the way Ctrl-C does, so that its finally blocks write what it finished
    # (a shell starts background jobs with SIGINT ignored, which leaves SIGTERM the way to stop them).
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        code = main(argv)
    except HmlfdError as e:
        if debug:
            cause = e.__cause__ or e.__context__  # kept even where `from None` hides it
            if cause is not None:
                traceback.print_exception(cause, file=sys.stderr)
                print("\nwhich became:\n", file=sys.stderr)
            traceback.print_exception(e, file=sys.stderr)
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
