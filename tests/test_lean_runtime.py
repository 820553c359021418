"""The serving runtime runs without the training stack: nothing on its path imports torch, transformers or librosa.

Each check runs in a fresh interpreter (this test process has long since imported torch), does real work through
the serving code, and lists the heavy modules that got imported. The dev environment has them all installed, so
an import that crept back in shows up here.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from shared_data import SPEECH
from test_deploy_static import load_runtime_requirements

REPO = Path(__file__).resolve().parent.parent
HEAVY = ("torch", "transformers", "librosa", "numba", "sentence_transformers")
CLIP = SPEECH / "cmusphinx_goforward.wav"


RR = load_runtime_requirements()


def runtime_distributions() -> set[str]:
    """The distributions a serving install has: requirements-runtime.lock's pins, the two packages, the venv's own."""
    names = {RR.normalize(name) for name, _, _ in RR.parse_lock(RR.RUNTIME_LOCK.read_text())}
    return names | {"speechmesh", "speechmesh-client", "pip", "setuptools"}  # pip, setuptools: every venv has them


def heavy_modules_after(code: str, tmp_path: Path) -> list[str]:
    """Run ``code`` in a new interpreter; return the HEAVY modules it imported, and fail on any imported module that
    comes from a distribution a serving install (``make run``, the image) does not have."""
    probe = (
        f"{code}\nimport json, sys, importlib.metadata as md\n"
        "owners = md.packages_distributions()\n"
        "tops = sorted({m.split('.')[0] for m in sys.modules})\n"
        "print(json.dumps({'heavy': sorted(m for m in %r if m in sys.modules),\n"
        "                  'owners': {t: owners[t] for t in tops if t in owners}}))\n" % (HEAVY,)
    )
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    found = json.loads(done.stdout.strip().splitlines()[-1])
    have = runtime_distributions()
    outside = {top: dists for top, dists in found["owners"].items()
               if not any(RR.normalize(d) in have for d in dists)}  # fmt: skip
    assert not outside, f"imported from distributions that requirements-runtime.lock lacks: {outside}"
    return found["heavy"]


def test_animating_with_a_transcript_through_the_cli_needs_no_torch(tmp_path):
    out = tmp_path / "out.json"
    code = (
        "from speechmesh.cli import main\n"
        f"assert main(['animate', {str(CLIP)!r}, '--text', 'go forward ten meters', '-o', {str(out)!r}]) == 0\n"
    )
    assert heavy_modules_after(code, tmp_path) == []
    frames = json.loads(out.read_text())
    assert frames["fps"] == 25 and frames["frame_count"] > 50 and len(frames["weights"]) == frames["frame_count"]


def test_the_servers_and_streaming_import_without_torch(tmp_path):
    code = (
        "import speechmesh.server.app, speechmesh.server.grpc_server, speechmesh.server.a2f, speechmesh.streaming\n"
        "from speechmesh.pipeline import Pipeline\n"
        "p = Pipeline()\n"
        "p.predictor\n"  # the bundled model's card and its ONNX graph, loaded as the servers load it
        "from speechmesh.text_features import word_embeddings\n"
        "vectors = word_embeddings(['hello', 'world'])\n"
        "assert len(vectors) == 2\n"
    )
    assert heavy_modules_after(code, tmp_path) == []


BUNDLED = REPO / "service" / "speechmesh" / "models" / "default"


def test_a_graph_exported_from_other_weights_is_refused(tmp_path):
    import onnx

    from speechmesh.errors import ModelDirError
    from speechmesh.inference import Predictor
    from speechmesh.onnx_export import WEIGHTS_DIGEST_KEY

    model_dir = tmp_path / "model"
    shutil.copytree(BUNDLED, model_dir)
    graph = onnx.load(str(model_dir / "model.onnx"))
    onnx.helper.set_model_props(graph, {WEIGHTS_DIGEST_KEY: "0" * 64})  # as if the weights were retrained since
    onnx.save(graph, str(model_dir / "model.onnx"))
    with pytest.raises(ModelDirError, match="exported from other weights.*export-onnx"):
        Predictor(model_dir)


def test_without_torch_jobs_that_need_the_network_say_how_to_get_it(tmp_path):
    """On a serving install (torch blocked here), loading weights as a network, or serving a model directory that
    has no ONNX graph (it would have to be exported), is a ModelDirError that names the training extra."""
    from test_text_onnx import BLOCK_TORCH

    model_dir = tmp_path / "model"
    shutil.copytree(BUNDLED, model_dir)
    (model_dir / "model.onnx").unlink()
    code = BLOCK_TORCH + (
        "import os\n"
        f"os.environ['SPEECHMESH_CACHE'] = {str(tmp_path / 'cache')!r}\n"
        "from speechmesh.errors import ModelDirError\n"
        "from speechmesh.inference import Predictor\n"
        "from speechmesh.modeldir import load_model_dir\n"
        "for job in (lambda: load_model_dir(%r), lambda: Predictor(%r)):\n"
        "    try:\n"
        "        job()\n"
        "    except ModelDirError as exc:\n"
        "        assert \"pip install 'speechmesh[train]'\" in str(exc), exc\n"
        "    else:\n"
        "        raise AssertionError('no error')\n" % (str(model_dir), str(model_dir))
    )
    assert heavy_modules_after(code, tmp_path) == []


def test_the_preprocessing_workers_never_import_torch():
    """The service's worker processes prepare requests with the model card alone: a model request served through
    them leaves torch unimported there, as on a serving install, which has no torch to import."""
    from speechmesh.pipeline import AnimateRequest, PipelineSettings
    from speechmesh.server.pool import PoolSettings, WorkerPool

    pool = WorkerPool(PipelineSettings(), PoolSettings(workers=1, prepare_mode="process"))
    pool.start()
    try:
        animation = pool.run(AnimateRequest(audio=CLIP.read_bytes(), text="go forward ten meters"), timeout=120)
        assert animation.weights.shape[0] > 50 and animation.weights.shape[1] == 52
        loaded = pool._executor.submit(eval, f"sorted(m for m in {HEAVY!r} if m in __import__('sys').modules)")
        assert loaded.result(timeout=60) == []
    finally:
        pool.close()
