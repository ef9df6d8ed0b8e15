"""The `lucidgames` command line: `main` parses the arguments and runs the command."""

from __future__ import annotations

import sys

from .parsers import build_parser


def _terminate(signum, frame):
    # a supervisor's SIGTERM unwinds like Ctrl-C: what the command started is stopped
    raise SystemExit(128 + signum)


def main(argv: list[str] | None = None) -> int:
    import signal

    args = build_parser().parse_args(argv)
    signal.signal(signal.SIGTERM, _terminate)
    try:
        return int(args.func(args) or 0)
    except BrokenPipeError:  # the reader of our output went away (`| head`): nothing to say to it
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the flush at exit cannot fail again
        return 0
    except (ValueError, RuntimeError) as exc:  # caller mistakes and unmet preconditions
        print(f"lucidgames {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
