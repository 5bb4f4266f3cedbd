"""``python -m gausstr.bench WHAT [options]``: the same as ``gausstr bench``, with the thread
defaults of :mod:`gausstr.threads` in the environment before torch loads."""

from ..threads import apply_env_defaults

apply_env_defaults()

import argparse  # noqa: E402
import sys  # noqa: E402

from . import add_arguments, cli_bench  # noqa: E402


def main(argv=None) -> int:
    from ..errors import GausstrError

    p = argparse.ArgumentParser(prog="python -m gausstr.bench")
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        return cli_bench(args)
    except GausstrError as e:  # one line, as `gausstr bench` prints it
        print(f"{p.prog}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
