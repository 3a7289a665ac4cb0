"""The ONNX export the ORT comparison runs (`benches/ort_webgpu.py`, `benches/web_ort.py`): ONNX
Runtime's CPU provider on the exported graph gives the engine's poses of the same frames."""

import os

import numpy as np
import onnxruntime as ort
import pytest
import torch

from conftest import ROOT, random_frame, write_png
from test_exactness import engine_poses
from thermalloc_train.export_onnx import export
from thermalloc_train.model import load
from thermalloc_train.preprocess import preprocess

TINY = os.path.join(ROOT, "weights-fixtures", "tiny.safetensors")


def test_the_exported_graph_gives_the_engines_poses(tmp_path, thermalloc_bin):
    rng = np.random.default_rng(3)
    raws = [random_frame(rng, 64, 96, sixteen=i % 2 == 0) for i in range(3)]
    paths = [write_png(str(tmp_path / f"{i}.png"), r) for i, r in enumerate(raws)]
    onnx = str(tmp_path / "tiny.onnx")
    export(TINY, onnx, batch=3)
    cfg = load(TINY).cfg
    x = torch.stack([preprocess(r, cfg) for r in raws]).numpy()
    session = ort.InferenceSession(onnx, providers=["CPUExecutionProvider"])
    assert [i.shape for i in session.get_inputs()] == [[3, 3, 64, 96]]
    got = session.run(None, {"input": x})[0]
    want = engine_poses(thermalloc_bin, TINY, paths, "cpu")
    assert got.shape == want.shape == (3, 7)
    np.testing.assert_allclose(got, want, rtol=0, atol=5e-5)
    # The quaternion columns are unit and in the w >= 0 hemisphere, as the engine prints them.
    np.testing.assert_allclose(np.linalg.norm(got[:, 3:], axis=1), 1, atol=1e-6)
    assert (got[:, 3] >= 0).all()


def test_a_batch_below_one_is_refused(tmp_path):
    with pytest.raises(ValueError, match="batch 0"):
        export(TINY, str(tmp_path / "x.onnx"), batch=0)
