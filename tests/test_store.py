"""The calibrator store on disk: version 0, activation, corruption refused, restart, no torch in service."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from calibrators import CalibratorFormatError, CalibratorSet
from calibrators.calset import PARTS
from calibrators.synthetic import miscalibrated_samples
from service.store import CalibratorStore

SHA = "ab" * 32


@pytest.fixture
def store(tmp_path):
    cs = CalibratorSet("temperature").fit(miscalibrated_samples(500, 0), model_sha256=SHA)
    cs.save(tmp_path / "bundle_calibrators.json")
    return CalibratorStore(tmp_path / "state", SHA, tmp_path / "bundle_calibrators.json", reload_interval=0.0)


def _new(store, seed=1, activate=True):
    cs = CalibratorSet("isotonic").fit(miscalibrated_samples(800, seed), model_sha256=SHA)
    with store.locked():
        return store.add_version(cs, store.active().version, "isotonic", {}, activate, "test")


def test_version_zero_is_the_bundle(store):
    assert store.active().version == 0 and store.active().calibrators.chosen_["dx"] == "temperature"


def test_add_activate_and_restart(store, tmp_path):
    v = _new(store)
    assert v == 1 and store.active().version == 1
    _new(store, 2, activate=False)
    assert store.active().version == 1 and store.version_numbers() == [0, 1, 2]
    store.activate(0, "rollback")
    again = CalibratorStore(tmp_path / "state", SHA, tmp_path / "bundle_calibrators.json")
    assert again.active().version == 0
    with pytest.raises(KeyError):
        store.activate(7, "nope")


def test_corrupted_version_is_refused_and_the_last_good_keeps_serving(store, tmp_path):
    v = _new(store)
    path = store.versions_dir / f"v{v:06d}.json"
    store.activate(0, "back")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # torn / corrupted file
    with pytest.raises(CalibratorFormatError):
        store.activate(v, "broken")
    assert store.active().version == 0
    # a pointer naming a file whose checksum no longer matches is refused too
    path.write_bytes(data.replace(b'"test"', b'"tamp"'))
    ptr = json.loads((store.root / "active.json").read_text())
    ptr.update(version=v, sha256="0" * 64)
    (store.root / "active.json").write_text(json.dumps(ptr))
    assert store.active().version == 0
    listing = {e["version"]: e["valid"] for e in store.list_versions()}
    assert listing[0] is True
    # a restart with a bad pointer falls back to a valid version instead of failing
    again = CalibratorStore(tmp_path / "state", SHA, tmp_path / "bundle_calibrators.json")
    assert again.active().version in (0, v)


def _part(cs: CalibratorSet, p: str) -> dict:
    return cs.score_.to_dict() if p == "score" else cs.regressors_[p].to_dict()


def test_a_combined_set_is_stored_and_read_back_bound_to_the_model(store):
    current = store.active().calibrators
    new = CalibratorSet("isotonic").fit(miscalibrated_samples(800, 4), model_sha256=SHA)
    take = {p: p in ("dx", "log_l") for p in PARTS}
    both = CalibratorSet.combine(current, new, take)
    evaluation = {"per_variable": {"dx": {"ece_current": 0.2, "ece_new": 0.1, "taken": "new"}}}
    with store.locked():
        v = store.add_version(both, 0, "isotonic", evaluation, True, "mixed")
    got = store.active()
    assert got.version == v and got.record["evaluation"] == evaluation
    for p in PARTS:
        src = new if take[p] else current
        assert _part(got.calibrators, p) == _part(src, p), p
        assert got.calibrators.chosen_[p] == src.chosen_[p]
    assert got.calibrators.model_sha256_ == SHA


def test_calibrators_of_another_model_are_refused(store, tmp_path):
    cs = CalibratorSet("temperature").fit(miscalibrated_samples(300, 3), model_sha256="cd" * 32)
    record = {"version": 5, "parent": 0, "calibrators": cs.to_dict()}
    (store.versions_dir / "v000005.json").write_text(json.dumps(record))
    with pytest.raises(CalibratorFormatError, match="not for this model"):
        store.read_version(5)


def test_importing_the_service_leaves_torch_out():
    code = "import sys, service.app, calidet.cli; service.app.create_app(); calidet.cli.build_parser(); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
