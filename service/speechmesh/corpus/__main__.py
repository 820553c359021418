"""``python -m speechmesh.corpus synth|pseudo-label ...``"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from ..errors import SpeechmeshError
from .cli import add_commands


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m speechmesh.corpus", description="speechmesh training corpora")
    add_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except SpeechmeshError as exc:
        print(f"speechmesh: error: {exc.detail}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
