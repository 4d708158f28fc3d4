"""The model bundle: ``detector.onnx`` + ``manifest.json`` + ``calibrators.json`` (+ README model card).

The manifest carries everything needed to run the model: geometry, target normalisation, decoding,
class names, the ONNX file's sha256 and training metrics. Loading verifies the checksum.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .decode import DecodeConfig, Normalisation
from .geometry import BEVGeometry

MANIFEST_SCHEMA = "calidet.bundle"
MANIFEST_VERSION = 1
ONNX_NAME = "detector.onnx"
MANIFEST_NAME = "manifest.json"
CALIBRATORS_NAME = "calibrators.json"


class BundleError(ValueError):
    """A bundle is missing files, malformed, or fails its checksum."""


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclass
class Bundle:
    root: Path
    manifest: dict[str, Any]
    geometry: BEVGeometry
    normalisation: Normalisation
    decode: DecodeConfig
    onnx_sha256: str

    @property
    def onnx_path(self) -> Path:
        return self.root / ONNX_NAME

    @property
    def calibrators_path(self) -> Path:
        return self.root / CALIBRATORS_NAME

    @property
    def name(self) -> str:
        return str(self.manifest.get("name", self.root.name))

    @property
    def class_names(self) -> list[str]:
        return list(self.manifest.get("class_names", ["Car"]))


def is_bundle_dir(path: Path) -> bool:
    """Whether ``path`` holds a bundle's manifest: an earlier output that a new bundle may replace."""
    return (Path(path) / MANIFEST_NAME).is_file()


def write_manifest(root: str | Path, manifest: dict[str, Any]) -> Path:
    root = Path(root)
    manifest = {"schema": MANIFEST_SCHEMA, "schema_version": MANIFEST_VERSION, **manifest}
    manifest["onnx_sha256"] = sha256_file(root / ONNX_NAME)
    path = root / MANIFEST_NAME
    path.write_text(json.dumps(manifest, indent=1, sort_keys=True))
    return path


def load_bundle(root: str | Path, verify: bool = True) -> Bundle:
    root = Path(root)
    for name in (ONNX_NAME, MANIFEST_NAME):
        if not (root / name).is_file():
            raise BundleError(f"bundle {root}: missing {name}")
    try:
        manifest = json.loads((root / MANIFEST_NAME).read_text())
    except json.JSONDecodeError as exc:
        raise BundleError(f"bundle {root}: manifest.json is not valid JSON ({exc})") from None
    if manifest.get("schema") != MANIFEST_SCHEMA or manifest.get("schema_version") != MANIFEST_VERSION:
        raise BundleError(f"bundle {root}: unsupported manifest schema")
    sha = manifest.get("onnx_sha256")
    if verify:
        actual = sha256_file(root / ONNX_NAME)
        if actual != sha:
            raise BundleError(
                f"bundle {root}: detector.onnx sha256 {actual[:12]}... does not match the manifest"
            )
    try:
        geom = BEVGeometry.from_dict(manifest["geometry"])
        norm = Normalisation.from_dict(manifest["normalisation"])
        dec = DecodeConfig.from_dict(manifest.get("decode", {}))
    except (KeyError, TypeError, ValueError) as exc:
        raise BundleError(f"bundle {root}: bad manifest ({exc})") from None
    return Bundle(root, manifest, geom, norm, dec, sha)
