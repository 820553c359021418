"""Where the tests find ``../shared`` (the read-only data beside the checkout), in one place.

The product never needs it; tests read real speech, video and a third-party avatar from it. Without it a test
that needs it skips on a developer's machine and fails under CI (see ``conftest.py``).
"""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
SPEECH = SHARED / "speech"  # 8 real clips with transcripts
CORPUS = SHARED / "corpus"  # 433 real English clips
GRID = SHARED / "video" / "grid_s1"  # talking-face video of one real speaker, with word alignments
ICT_FACEKIT = SHARED / "assets" / "ict-facekit" / "face_f16.npz"  # a real third-party ARKit rig
A2F_PROTOS = SHARED / "a2f-protos"  # NVIDIA's Audio2Face-3D gRPC interface, as published
