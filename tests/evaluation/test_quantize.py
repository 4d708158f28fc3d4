"""calidet quantize: the int8 bundle is smaller, checksummed anew, close to fp32 and carries calibrators
refitted through itself."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

pytest.importorskip("onnxruntime.quantization")

from calibrators import CalibratorSet  # noqa: E402
from detector.bev import encode_bev  # noqa: E402
from detector.bundle import load_bundle  # noqa: E402
from detector.kitti import KittiDataset  # noqa: E402
from detector.runtime import DetectorRuntime  # noqa: E402
from evaluation.quantize import quantize_bundle  # noqa: E402


def test_int8_bundle(default_bundle, sim_kitti, tmp_path):
    info = quantize_bundle(default_bundle, tmp_path / "int8", sim_kitti, range_frames=4)
    fp, q = load_bundle(default_bundle), load_bundle(tmp_path / "int8")
    assert q.onnx_sha256 == info["onnx_sha256"] != fp.onnx_sha256
    assert info["onnx_bytes"] < 0.5 * fp.onnx_path.stat().st_size
    manifest = json.loads((tmp_path / "int8" / "manifest.json").read_text())
    assert manifest["quantization"]["from_onnx_sha256"] == fp.onnx_sha256
    assert manifest["geometry"] == json.loads((default_bundle / "manifest.json").read_text())["geometry"]
    CalibratorSet.load(q.calibrators_path, expected_model_sha256=q.onnx_sha256)  # bound to the int8 model
    with pytest.raises(ValueError):
        CalibratorSet.load(q.calibrators_path, expected_model_sha256=fp.onnx_sha256)
    ds = KittiDataset(sim_kitti)
    bev = encode_bev(ds.read(ds.frame_ids("eval")[0]).points, fp.geometry)[None]
    s_fp, r_fp, _ = DetectorRuntime(fp).infer(bev)
    s_q, r_q, _ = DetectorRuntime(q).infer(bev)
    # loose bounds that every-layer int8 of today's default met too (max 0.24-0.27, r 0.966-0.97 on this
    # frame); with the heads float the shipped int8 copy is held closer below
    assert np.abs(s_q - s_fp).max() < 0.3 and np.corrcoef(s_q.ravel(), s_fp.ravel())[0, 1] > 0.95
    hot = s_fp[0, 0] > 0.5  # where cars are, the int8 boxes stay close too
    assert hot.any() and np.abs(r_q[0][:, hot] - r_fp[0][:, hot]).mean() < 0.2


def test_quantize_without_onnx_names_the_extra_and_keeps_out(
    default_bundle, sim_kitti, tmp_path, monkeypatch, capsys
):
    from calidet.cli import main

    out = tmp_path / "int8"
    out.mkdir()
    (out / "kept.txt").write_text("an earlier bundle")
    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx now fails, as in make serve's .venv-serve
    args = ["quantize", "--bundle", str(default_bundle), "--out", str(out), "--data", str(sim_kitti)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "'onnx' package" in err and "pip install -e '.[train]'" in err, err
    assert (out / "kept.txt").read_text() == "an earlier bundle"  # nothing removed before the check


def test_output_heads_stay_float(default_bundle, sim_kitti, tmp_path):
    """The nodes that write the score, box and log-variance outputs (and the score's logit before its
    sigmoid) keep float weights: their weight input is a float initializer, not an int8 one behind a
    DequantizeLinear; with ``float_heads=False`` it is int8; the manifest says which nodes stayed float."""
    import onnx

    from evaluation.quantize import output_heads

    heads = output_heads(load_bundle(default_bundle).onnx_path)
    assert len(heads) == 4  # score's conv + its sigmoid, reg, logvar
    for float_heads, out in ((True, tmp_path / "f"), (False, tmp_path / "q")):
        quantize_bundle(default_bundle, out, sim_kitti, range_frames=2, limit=2, float_heads=float_heads)
        graph = onnx.load(str(out / "detector.onnx")).graph
        producer = {o: n for n in graph.node for o in n.output}
        convs = [n for n in graph.node if n.name in heads and n.op_type == "Conv"]
        assert len(convs) == 3
        int8_weights = {
            n.name
            for n in convs
            if n.input[1] in producer and producer[n.input[1]].op_type == "DequantizeLinear"
        }
        manifest = json.loads((out / "manifest.json").read_text())
        if float_heads:
            assert int8_weights == set() and manifest["quantization"]["float_nodes"] == heads
        else:
            assert int8_weights == {n.name for n in convs} and manifest["quantization"]["float_nodes"] == []


def test_shipped_int8_bundle_is_the_int8_copy_of_the_shipped_default():
    """models/default-int8 is quantised from today's models/default (a new default must bring a new int8
    copy), carries calibrators bound to its own ONNX and answers close to the fp32 model."""
    from tests.conftest import ROOT

    fp, q = load_bundle(ROOT / "models" / "default"), load_bundle(ROOT / "models" / "default-int8")
    manifest = json.loads((ROOT / "models" / "default-int8" / "manifest.json").read_text())
    assert manifest["quantization"]["from_onnx_sha256"] == fp.onnx_sha256
    assert (
        manifest["quantization"]["float_nodes"]
        and manifest["geometry"]
        == json.loads((ROOT / "models" / "default" / "manifest.json").read_text())["geometry"]
    )
    CalibratorSet.load(q.calibrators_path, expected_model_sha256=q.onnx_sha256)
    from detector.sim.generate import simulate_frame

    bev = encode_bev(simulate_frame("kitti64", 0, 0).scan.points, fp.geometry)[None]
    s_fp, r_fp, v_fp = DetectorRuntime(fp).infer(bev)
    s_q, r_q, v_q = DetectorRuntime(q).infer(bev)
    assert np.corrcoef(s_q.ravel(), s_fp.ravel())[0, 1] > 0.98
    hot = s_fp[0, 0] > 0.5
    assert hot.any() and np.abs(r_q[0][:, hot] - r_fp[0][:, hot]).mean() < 0.1
    assert np.abs(v_q[0][:, hot] - v_fp[0][:, hot]).mean() < 0.3


def test_output_heads_walk_back_to_the_linear_layer_and_refuse_what_they_cannot_keep(tmp_path):
    """From each output back through activations and reshapes to its Conv / Gemm / MatMul; an output that
    no linear layer computes, or a graph with unnamed nodes, is refused rather than quantised silently."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from evaluation.quantize import output_heads

    w = numpy_helper.from_array(np.ones((2, 1, 1, 1), np.float32), "w")
    shape = numpy_helper.from_array(np.array([1, 2, 4], np.int64), "shape")

    def save(nodes, outputs, name):
        x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1, 2, 2])
        outs = [helper.make_tensor_value_info(o, TensorProto.FLOAT, None) for o in outputs]
        model = helper.make_model(helper.make_graph(nodes, "g", [x], outs, [w, shape]))
        onnx.save(model, str(tmp_path / name))
        return tmp_path / name

    conv = helper.make_node("Conv", ["x", "w"], ["c"], name="head")
    flat = helper.make_node("Reshape", ["c", "shape"], ["r"], name="flat")
    sig = helper.make_node("Sigmoid", ["r"], ["score"], name="sig")
    box = helper.make_node("Conv", ["x", "w"], ["box"], name="box")
    assert output_heads(save([conv, flat, sig, box], ["score", "box"], "ok.onnx")) == [
        "box",
        "flat",
        "head",
        "sig",
    ]
    add = helper.make_node("Add", ["c", "c"], ["sum"], name="add")
    with pytest.raises(ValueError, match="no Conv"):
        output_heads(save([conv, add], ["sum"], "add.onnx"))
    unnamed = helper.make_node("Conv", ["x", "w"], ["box"])
    with pytest.raises(ValueError, match="unique names"):
        output_heads(save([unnamed], ["box"], "unnamed.onnx"))


def test_quantize_refuses_an_out_that_is_an_input_or_not_a_bundle(
    default_bundle, sim_kitti, tmp_path, capsys
):
    import shutil

    from calidet.cli import main

    default_bundle = shutil.copytree(default_bundle, tmp_path / "bundle")  # a copy: were it removed...
    before = sorted(p.name for p in sim_kitti.iterdir())
    for out in (sim_kitti, default_bundle):  # it removed the dataset / the bundle it was reading
        args = ["quantize", "--bundle", str(default_bundle), "--out", str(out), "--data", str(sim_kitti)]
        assert main(args) == 2
        assert "would overwrite the input" in capsys.readouterr().err
    assert (
        sorted(p.name for p in sim_kitti.iterdir()) == before and (default_bundle / "detector.onnx").is_file()
    )
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    args = ["quantize", "--bundle", str(default_bundle), "--out", str(mine), "--data", str(sim_kitti)]
    assert main(args) == 2 and "holds other files" in capsys.readouterr().err
    assert (mine / "notes.txt").read_text() == "keep"
