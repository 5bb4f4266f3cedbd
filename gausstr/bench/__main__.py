"""``python -m gausstr.bench WHAT [options]``: the same as ``gausstr bench``, with the thread
defaults of :mod:`gausstr.threads` in the environment before torch loads."""

from ..threads import apply_env_defaults

apply_env_defaults()

import argparse  # noqa: E402
import sys  # noqa: E402

from . import add_arguments, cli_bench  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m gausstr.bench")
    add_arguments(p)
    return cli_bench(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
