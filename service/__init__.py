"""calidet's HTTP service: FastAPI + onnxruntime, calibrated detections, online recalibration. No torch."""
