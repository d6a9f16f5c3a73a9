"""OpenVINO's model cache behind clvit's compiles: a second compile of the same model loads the
blob the first one wrote, and computes the same; the cache can be moved or turned off."""

from __future__ import annotations

import os

import numpy as np
import pytest

ov = pytest.importorskip("openvino")

from clvit.checkpoint import ModelMeta  # noqa: E402
from clvit.openvino_ir import compile_cache_dir, compile_ir  # noqa: E402


def tiny_model():
    """x -> relu(x) * 2 on (1, 3, 8, 8)."""
    x = ov.opset13.parameter([1, 3, 8, 8], ov.Type.f32)
    two = ov.opset13.constant(np.full((1, 1, 1, 1), 2.0, np.float32))
    return ov.Model([ov.opset13.multiply(ov.opset13.relu(x), two)], [x])


def test_the_second_compile_loads_the_cached_blob(tmp_path, monkeypatch):
    monkeypatch.setenv("CLVIT_OPENVINO_CACHE", str(tmp_path / "cache"))
    meta = ModelMeta(model="tiny", width=8, height=8)
    batch = np.linspace(-1, 1, 3 * 64, dtype=np.float32).reshape(1, 3, 8, 8)
    ov.save_model(tiny_model(), tmp_path / "tiny.xml")  # read twice, as two runs of a command would
    first = compile_ir(ov.Core().read_model(tmp_path / "tiny.xml"), meta, tmp_path / "tiny.xml", "fp32").run(batch)
    blobs = list((tmp_path / "cache").rglob("*.blob"))
    assert len(blobs) == 1 and blobs[0].stat().st_size > 0
    second = compile_ir(ov.Core().read_model(tmp_path / "tiny.xml"), meta, tmp_path / "tiny.xml", "fp32").run(batch)
    assert list((tmp_path / "cache").rglob("*.blob")) == blobs  # reused, not written again
    assert np.array_equal(first, second) and np.array_equal(first, np.maximum(batch, 0) * 2)


def test_the_cache_folder_follows_the_environment(tmp_path, monkeypatch):
    monkeypatch.delenv("CLVIT_OPENVINO_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compile_cache_dir() == tmp_path / "xdg" / "clvit" / "openvino"
    monkeypatch.setenv("CLVIT_OPENVINO_CACHE", "")
    assert compile_cache_dir() is None
    if os.geteuid() != 0:  # root writes anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        monkeypatch.setenv("CLVIT_OPENVINO_CACHE", str(locked))
        assert compile_cache_dir() is None
    monkeypatch.setenv("CLVIT_OPENVINO_CACHE", str(tmp_path / "a-file"))
    (tmp_path / "a-file").write_text("not a folder")
    assert compile_cache_dir() is None


def test_each_precision_has_its_own_cached_blob(tmp_path, monkeypatch):
    """OpenVINO's cache key leaves the precision hint out: a bf16 compile that loaded the fp32
    blob of the same model computed NaN. Each precision keeps its own, and computes alike."""
    from clvit.openvino_ir import cpu_features

    if not cpu_features().get("bf16"):
        pytest.skip("this CPU has no bf16")
    monkeypatch.setenv("CLVIT_OPENVINO_CACHE", str(tmp_path / "cache"))
    meta = ModelMeta(model="tiny", width=8, height=8)
    batch = np.linspace(-1, 1, 3 * 64, dtype=np.float32).reshape(1, 3, 8, 8)
    ov.save_model(tiny_model(), tmp_path / "tiny.xml")
    for precision in ("fp32", "bf16", "fp32", "bf16"):
        runner = compile_ir(ov.Core().read_model(tmp_path / "tiny.xml"), meta, tmp_path / "tiny.xml", precision)
        assert np.allclose(runner.run(batch), np.maximum(batch, 0) * 2, atol=0.02), precision
    assert len(list((tmp_path / "cache").rglob("*.blob"))) == 2
