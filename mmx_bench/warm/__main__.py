"""python -m mmx_bench.warm serve SOCKET | start SOCKET | run SOCKET COMMAND..."""

import sys


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) >= 3 and args[0] == "run":
        from mmx_bench.warm.client import run  # the client imports nothing heavy

        return run(args[1], args[2:])
    if len(args) == 2 and args[0] in ("serve", "start"):
        from mmx_bench.warm.server import Server, start

        if args[0] == "start":
            return start(args[1])
        Server(args[1]).serve_forever()
        return 0
    print("usage: python -m mmx_bench.warm serve SOCKET | start SOCKET | run SOCKET COMMAND...", file=sys.stderr)
    return 2


sys.exit(main())
