"""``python -m speechmesh.corpus synth|pseudo-label ...``: the same commands as ``speechmesh synth|pseudo-label``."""

from __future__ import annotations

import sys

from ..cli import main

if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
