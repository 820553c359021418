"""The server's layers point down: the gRPC front end and the settings never import the REST app."""

from __future__ import annotations

import subprocess
import sys

import pytest


def test_grpc_and_settings_do_not_import_the_rest_app():
    code = (
        "import sys\n"
        "from speechmesh.server.settings import ServerSettings\n"
        "opts = ServerSettings(api_keys=[], cors_origins=[]).uvicorn_options()\n"
        "assert opts['http'].head_timeout == 10.0, opts\n"
        "import speechmesh.server.grpc_server\n"
        "assert 'speechmesh.server.app' not in sys.modules, 'the REST app was imported'\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]


def test_common_checks():
    from speechmesh.errors import InvalidTextError
    from speechmesh.server.common import bearer_matches, check_text_length, request_id, resolve_backend
    from speechmesh.server.problems import ModelUnavailableError

    keys = [b"k1", b"secret"]
    assert bearer_matches(b"Bearer secret", keys) and bearer_matches("bearer  k1", keys)
    assert not bearer_matches(b"Basic secret", keys) and not bearer_matches(b"Bearer ", keys)
    assert (
        not bearer_matches(None, keys)
        and not bearer_matches("", keys)
        and not bearer_matches(b"", keys)
        and not bearer_matches(b"Bearer secret", [])
    )
    assert request_id("abc-1.2:3") == "abc-1.2:3"
    fresh = request_id("bad id!")
    assert fresh != "bad id!" and len(fresh) == 20 and request_id(None) != fresh
    assert resolve_backend(None, "procedural", False) == "procedural"
    with pytest.raises(ModelUnavailableError):
        resolve_backend("model", "procedural", False)
    with pytest.raises(Exception, match="unknown backend"):
        resolve_backend("nope", "model", True)
    check_text_length("abc", 3)
    with pytest.raises(InvalidTextError):
        check_text_length("abcd", 3)
