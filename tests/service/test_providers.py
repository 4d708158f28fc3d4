"""CALIDET_PROVIDERS: onnxruntime execution providers by preference, parsed and checked at start, a CPU
fallback with a warning for one this onnxruntime build lacks, and the providers in use reported by
/v1/model and /metrics of the real service."""

from __future__ import annotations

import logging
import os
import subprocess
import sys

import httpx
import numpy as np
import onnxruntime as ort
import pytest
from pydantic import ValidationError

from detector.bev import encode_bev
from detector.bundle import load_bundle
from detector.runtime import CPU, DetectorRuntime, parse_providers
from detector.sim.generate import simulate_frame
from service.launch import ROOT, ServiceProcess
from service.settings import Settings

CUDA = "CUDAExecutionProvider"
# providers this onnxruntime build does not have (CUDA on the CPU wheel; CoreML off macOS)
ABSENT = [
    name
    for name, provider in (("cuda", CUDA), ("coreml", "CoreMLExecutionProvider"))
    if provider not in ort.get_available_providers()
]


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        ("cpu", [CPU]),
        ("cuda,cpu", [CUDA, CPU]),
        ("cuda", [CUDA, CPU]),  # CPU is always the last resort
        (" CUDA , Cpu ", [CUDA, CPU]),
        ("tensorrt,cuda", ["TensorrtExecutionProvider", CUDA, CPU]),
        ("CUDAExecutionProvider,CPUExecutionProvider", [CUDA, CPU]),
        (["cuda", "cpu"], [CUDA, CPU]),
    ],
)
def test_parse_providers(spec, expected):
    assert parse_providers(spec) == expected


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("gpu", "unknown onnxruntime execution provider 'gpu'"),
        ("cuda,,cpu", "empty provider name"),
        ("", "empty provider name"),
        ("cuda,CUDA", "given twice"),
        ("cpu,cuda", "cpu must come last"),
    ],
)
def test_bad_providers_are_refused(spec, message):
    with pytest.raises(ValueError, match=message):
        parse_providers(spec)
    with pytest.raises(ValidationError, match=message):
        Settings(providers=spec)


def test_default_is_cpu(monkeypatch):
    monkeypatch.delenv("CALIDET_PROVIDERS", raising=False)
    assert Settings().execution_providers == [CPU]
    monkeypatch.setenv("CALIDET_PROVIDERS", "cuda,cpu")
    assert Settings().execution_providers == [CUDA, CPU]


def test_serve_with_bad_providers_fails_at_start_with_a_clear_error(tmp_path):
    env = {**os.environ, "CALIDET_PROVIDERS": "cuda,gpu", "CALIDET_STATE_DIR": str(tmp_path)}
    r = subprocess.run(
        [sys.executable, "-m", "calidet", "serve", "--port", "0"],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode != 0
    assert "providers" in r.stderr and "unknown onnxruntime execution provider 'gpu'" in r.stderr


@pytest.mark.skipif(not ABSENT, reason="this onnxruntime build has every provider tried here")
@pytest.mark.parametrize("absent", ABSENT)
def test_an_absent_provider_falls_back_to_cpu_with_a_warning(absent, default_bundle, caplog):
    bundle = load_bundle(default_bundle)
    with caplog.at_level(logging.WARNING, logger="calidet.runtime"):
        rt = DetectorRuntime(bundle, threads=1, providers=f"{absent},cpu")
    wanted = parse_providers(absent)[0]
    assert rt.requested_providers == [wanted, CPU]
    assert rt.providers == [CPU] and rt.missing_providers == [wanted]
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any(wanted in m and "not available in this onnxruntime build" in m for m in warnings), warnings
    # and it detects the same as a CPU-only runtime
    bev = encode_bev(simulate_frame("kitti64", 5, 0).scan.points, bundle.geometry)[None]
    cpu = DetectorRuntime(bundle, threads=1)
    for a, b in zip(rt.infer(bev), cpu.infer(bev), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.skipif(CUDA in ort.get_available_providers(), reason="this onnxruntime build has CUDA")
def test_the_service_reports_the_providers_in_use(default_bundle, tmp_path):
    svc = ServiceProcess(default_bundle, tmp_path, providers="cuda,cpu")
    with svc:
        model = httpx.get(svc.url + "/v1/model", timeout=10).json()
        assert model["execution_providers"] == {"in_use": [CPU], "requested": [CUDA, CPU]}
        metrics = httpx.get(svc.url + "/metrics", timeout=10).text
    assert f'calidet_execution_provider{{provider="{CPU}",rank="0"}} 1.0' in metrics
    assert "calidet_execution_providers_missing 1.0" in metrics
    assert (
        CUDA
        not in metrics.split("calidet_execution_providers_missing")[0].split("calidet_execution_provider{")[
            -1
        ]
    )
    log = svc.proc.stdout.read().decode(errors="replace")
    assert f"{CUDA} is not available in this onnxruntime build" in log, log[-2000:]


# --- onnxruntime thread spinning (CALIDET_ONNX_SPINNING) --------------------------------------------------


@pytest.mark.parametrize(
    ("value", "mode"),
    [
        ("run", "run"),
        ("on", "on"),
        ("off", "off"),
        (" RUN ", "run"),
        ("true", "on"),
        ("0", "off"),
        (False, "off"),
    ],
)
def test_spinning_settings_accept_the_three_modes_and_booleans(monkeypatch, value, mode):
    from detector.runtime import spinning_mode

    assert spinning_mode(value) == mode
    monkeypatch.setenv("CALIDET_ONNX_SPINNING", str(value))
    assert Settings().onnx_spinning == mode


def test_spinning_defaults_to_run_and_refuses_other_values(monkeypatch):
    monkeypatch.delenv("CALIDET_ONNX_SPINNING", raising=False)
    assert Settings().onnx_spinning == "run"
    monkeypatch.setenv("CALIDET_ONNX_SPINNING", "sometimes")
    with pytest.raises(ValidationError, match="expected one of run, on, off"):
        Settings()


def test_spinning_run_spins_only_inside_a_run(default_bundle):
    """``run``: the pool threads may spin while a run is active (allow_spinning 1) and stop when it returns
    (force_spinning_stop 1), so an idle service burns no CPU after a request; ``on`` goes on spinning."""
    import time

    bundle = load_bundle(default_bundle)
    frame = simulate_frame("kitti64", 0, 0)
    bev = encode_bev(frame.scan.points, bundle.geometry)[None]
    burnt = {}
    for mode in ("run", "on"):
        rt = DetectorRuntime(bundle, threads=2, spinning=mode)
        opts = rt.session.get_session_options()
        assert opts.get_session_config_entry("session.intra_op.allow_spinning") == "1"
        if mode == "run":
            assert opts.get_session_config_entry("session.force_spinning_stop") == "1"
        else:
            with pytest.raises(RuntimeError, match="does not have"):
                opts.get_session_config_entry("session.force_spinning_stop")
        rt.infer(bev)
        cpu = time.process_time()
        time.sleep(0.3)
        burnt[mode] = (time.process_time() - cpu) * 1e3
        del rt
    assert burnt["run"] < 5.0, burnt
    assert burnt["on"] > burnt["run"], burnt
