"""The model alone, in one run on one input: onnxruntime against torch eager (same model, threads and
input), achieved GFLOP/s against this machine's measured float32 matrix-multiply rate, onnxruntime graph
optimisation levels, batching, and fp16 / int8 variants of the ONNX model with their latency and their
cost in BEV AP and ECE on kitti64 eval frames.

    python benchmarks/bench_inference.py [--bundle models/default] [--data data/kitti64] [--frames 150]
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from calibrators import CalibratorSet  # noqa: E402
from detector.bev import encode_bev  # noqa: E402
from detector.bundle import ONNX_NAME, load_bundle, write_manifest  # noqa: E402
from detector.runtime import DetectorRuntime  # noqa: E402
from detector.sim.generate import simulate_frame  # noqa: E402


def times_ms(f, reps: int = 15, warm: int = 2) -> list[float]:
    for _ in range(warm):
        f()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        f()
        ts.append((time.perf_counter() - t) * 1e3)
    return ts


def median_ms(f, reps: int = 15) -> float:
    return statistics.median(times_ms(f, reps))


def best_ms(f, reps: int = 7) -> float:
    return min(times_ms(f, reps, warm=1))


def matmul_gflops(threads: int, n: int = 2048) -> float:
    """Best float32 GEMM rate with ``threads`` BLAS threads (numpy's BLAS, limited by threadpoolctl)."""
    a = np.random.default_rng(0).standard_normal((n, n), dtype=np.float32)
    b = np.random.default_rng(1).standard_normal((n, n), dtype=np.float32)
    try:
        from threadpoolctl import threadpool_limits

        with threadpool_limits(threads):
            ms = best_ms(lambda: a @ b)
    except ImportError:
        ms = best_ms(lambda: a @ b)
    return 2 * n**3 / (ms / 1e3) / 1e9


def model_flops(onnx_path: Path, input_shape: tuple[int, ...]) -> float:
    """Multiply-adds x 2 of every Conv / ConvTranspose at batch 1, from ONNX shape inference."""
    import onnx
    from onnx import shape_inference

    m = onnx.load(str(onnx_path))
    inp = m.graph.input[0].type.tensor_type.shape.dim
    inp[0].dim_value = 1
    for d, v in zip(inp[1:], input_shape, strict=True):
        d.dim_value = v
    m = shape_inference.infer_shapes(m)
    shapes = {}
    for vi in list(m.graph.value_info) + list(m.graph.input) + list(m.graph.output):
        shapes[vi.name] = [d.dim_value for d in vi.type.tensor_type.shape.dim]
    weights = {t.name: list(t.dims) for t in m.graph.initializer}
    flops = 0.0
    for node in m.graph.node:
        if node.op_type not in ("Conv", "ConvTranspose"):
            continue
        w = weights[node.input[1]]
        if node.op_type == "Conv":
            out = shapes[node.output[0]]
            flops += 2.0 * np.prod(out) * (w[1] * w[2] * w[3])  # w: (Cout, Cin/g, kh, kw)
        else:
            x = shapes[node.input[0]]
            flops += 2.0 * np.prod(x) * (w[1] * w[2] * w[3])  # w: (Cin, Cout/g, kh, kw)
    return flops


def variant_bundle(src: Path, dst: Path, onnx_file: Path) -> Path:
    """A copy of the bundle with another ONNX file and its checksum (calibrators re-bound to it)."""
    shutil.copytree(src, dst)
    shutil.copy(onnx_file, dst / ONNX_NAME)
    manifest = json.loads((dst / "manifest.json").read_text())
    write_manifest(dst, manifest)
    b = load_bundle(dst)
    cs = CalibratorSet.load(src / "calibrators.json")
    cs.model_sha256_ = b.onnx_sha256
    cs.save(dst / "calibrators.json")
    return dst


def quality(bundle_dir: Path, data: Path, frames: int) -> dict:
    from detector.evaluation import kitti_bev_ap
    from evaluation.evaluate import collect

    b = load_bundle(bundle_dir)
    got = collect(b, data, "eval", limit=frames, threads=2, progress=False)
    cs = CalibratorSet.load(b.calibrators_path, expected_model_sha256=b.onnx_sha256)
    ap = kitti_bev_ap(got["results"], b.geometry)
    return {
        "ap_moderate": round(ap["moderate"]["ap40"], 2),
        "ap_hard": round(ap["hard"]["ap40"], 2),
        "ece_uncal": round(CalibratorSet.identity().evaluate(got["samples"])["table"]["avg"], 4),
        "ece_cal": round(cs.evaluate(got["samples"])["table"]["avg"], 4),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bundle", type=Path, default=ROOT / "models" / "default")
    ap.add_argument("--data", type=Path, default=ROOT / "data" / "kitti64")
    ap.add_argument(
        "--frames", type=int, default=150, help="kitti64 eval frames for the AP / ECE of variants"
    )
    ap.add_argument("--checkpoint", type=Path, default=ROOT / "runs" / "default" / "last.pt")
    args = ap.parse_args()
    bundle = load_bundle(args.bundle)
    pts = simulate_frame("kitti64", 0, 0).scan.points
    bev = encode_bev(pts, bundle.geometry)[None]
    flops = model_flops(bundle.onnx_path, bundle.geometry.input_shape)
    print(f"model: {flops / 1e9:.2f} GFLOP per frame (Conv + ConvTranspose), input {bev.shape}")
    res: dict = {"gflop_per_frame": flops / 1e9}

    # -- onnxruntime vs torch eager, 1 and 2 threads -------------------------------------------------
    torch_model = None
    try:
        import torch

        if args.checkpoint.is_file():
            from training.train import load_checkpoint

            torch_model = load_checkpoint(args.checkpoint)[0]
    except ImportError:
        pass
    for threads in (1, 2):
        peak = matmul_gflops(threads)
        rt = DetectorRuntime(bundle, threads=threads)
        ort_ms = median_ms(lambda rt=rt: rt.infer(bev))
        line = (
            f"{threads} thread(s): GEMM peak {peak:6.1f} GFLOP/s | onnxruntime {ort_ms:6.1f} ms "
            f"= {flops / ort_ms / 1e6:5.1f} GFLOP/s ({100 * flops / ort_ms / 1e6 / peak:3.0f} % of GEMM)"
        )
        res[f"t{threads}"] = {"gemm_gflops": peak, "ort_ms": ort_ms}
        if torch_model is not None:
            torch.set_num_threads(threads)
            x = torch.from_numpy(bev)

            def run_torch(x=x):
                with torch.no_grad():
                    torch_model(x)

            torch_ms = median_ms(run_torch)
            res[f"t{threads}"]["torch_ms"] = torch_ms
            line += f" | torch eager {torch_ms:6.1f} ms = {flops / torch_ms / 1e6:5.1f} GFLOP/s | ratio {torch_ms / ort_ms:.2f}x"
        print(line)

    # -- graph optimisation levels and batching ------------------------------------------------------
    for level in ("disable", "basic", "extended", "all"):
        rt = DetectorRuntime(bundle, threads=2, optimization=level)
        ms = median_ms(lambda rt=rt: rt.infer(bev))
        res[f"opt_{level}_ms"] = ms
        print(f"graph optimisation {level:<8}: {ms:6.1f} ms")
    rt = DetectorRuntime(bundle, threads=2)
    for batch in (1, 2, 4):
        xb = np.repeat(bev, batch, axis=0)
        ms = median_ms(lambda xb=xb: rt.infer(xb), reps=8)
        res[f"batch{batch}_ms_per_frame"] = ms / batch
        print(f"batch {batch}: {ms / batch:6.1f} ms per frame")

    # -- fp16 and int8 variants, with their AP / ECE cost ----------------------------------------------
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        variants = {"fp32": args.bundle}
        try:
            import onnx
            from onnxruntime.transformers.float16 import convert_float_to_float16

            m16 = convert_float_to_float16(onnx.load(str(bundle.onnx_path)), keep_io_types=True)
            onnx.save(m16, str(tmp / "fp16.onnx"))
            variants["fp16"] = variant_bundle(args.bundle, tmp / "b16", tmp / "fp16.onnx")
        except Exception as exc:  # noqa: BLE001 - report and go on
            print(f"fp16 conversion failed: {exc}")
        try:
            from evaluation.quantize import quantize_onnx

            frames = (simulate_frame("kitti64", 123, i).scan.points for i in range(16))
            quantize_onnx(
                bundle.onnx_path, tmp / "int8.onnx", (encode_bev(p, bundle.geometry)[None] for p in frames)
            )
            variants["int8"] = variant_bundle(args.bundle, tmp / "b8", tmp / "int8.onnx")
        except Exception as exc:  # noqa: BLE001
            print(f"int8 quantisation failed: {exc}")
        for name, bdir in variants.items():
            b = load_bundle(bdir)
            rt = DetectorRuntime(b, threads=2)
            ms = median_ms(lambda rt=rt: rt.infer(bev))
            q = quality(bdir, args.data, args.frames) if args.data.is_dir() else {}
            res[f"variant_{name}"] = {"ms": ms, "bytes": (Path(bdir) / ONNX_NAME).stat().st_size, **q}
            print(
                f"{name}: {ms:6.1f} ms, {(Path(bdir) / ONNX_NAME).stat().st_size / 1e6:.1f} MB"
                + (
                    f", on {args.frames} kitti64 eval frames: AP moderate {q['ap_moderate']:.2f}, hard {q['ap_hard']:.2f},"
                    f" avg ECE uncalibrated {q['ece_uncal']:.4f}, calibrated {q['ece_cal']:.4f}"
                    if q
                    else ""
                )
            )
    print(json.dumps(res, default=float))


if __name__ == "__main__":
    main()
