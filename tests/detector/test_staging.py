"""Outputs moved into place only when whole (detector/staging.py), and the CLI's one-line errors."""

from __future__ import annotations

import pytest

from calidet.cli import main
from detector.bundle import is_bundle_dir
from detector.staging import staged_dir, staged_file


def test_a_staged_directory_replaces_a_previous_output_only_when_complete(tmp_path):
    out = tmp_path / "bundle"
    out.mkdir()
    (out / "manifest.json").write_text("old")
    with pytest.raises(RuntimeError), staged_dir(out, replaces=is_bundle_dir) as stage:
        (stage / "manifest.json").write_text("half")
        raise RuntimeError("the work failed")
    assert (out / "manifest.json").read_text() == "old"  # untouched
    with staged_dir(out, replaces=is_bundle_dir) as stage:
        (stage / "manifest.json").write_text("new")
    assert (out / "manifest.json").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bundle"]  # no stage or old copy left


def test_an_output_over_an_input_or_a_foreign_directory_is_refused(tmp_path):
    data = tmp_path / "data"
    (data / "velodyne").mkdir(parents=True)
    for out in (data, data / "velodyne", tmp_path):
        with pytest.raises(ValueError, match="would overwrite the input"), staged_dir(out, [data]):
            pass
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="holds other files"), staged_dir(precious, replaces=lambda d: False):
        pass
    assert (precious / "notes.txt").read_text() == "mine"
    bag = tmp_path / "run.bag"
    bag.write_bytes(b"a bag")
    with pytest.raises(ValueError, match="would overwrite the input"), staged_file(bag, [bag]):
        pass
    assert bag.read_bytes() == b"a bag"
    out = tmp_path / "dets.jsonl"
    out.write_text("earlier run")
    with pytest.raises(RuntimeError), staged_file(out) as tmp:
        tmp.write_text("half")
        raise RuntimeError
    assert out.read_text() == "earlier run"


def test_cli_errors_from_paths_and_libraries_are_one_line(default_bundle, tmp_path, capsys):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    assert (
        main(
            ["simulate", "--profile", "kitti64", "--frames", "1", "--seed", "1", "--out", str(a_file / "sub")]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert err.startswith("calidet simulate: error:") and "Traceback" not in err, err
    bag = tmp_path / "damaged.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 4)  # a library's error: rosbags cannot read it
    args = [
        "detect",
        "--bag",
        str(bag),
        "--topic",
        "/p",
        "--bundle",
        "models/default",
        "--out",
        str(tmp_path / "o"),
    ]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("calidet detect: error: AnyReaderError") and "Traceback" not in err, err


def test_modelcard_errors_name_the_command(tmp_path, capsys):
    assert main(["modelcard", "--bundle", str(tmp_path / "none"), "--command", "make it"]) == 2
    assert capsys.readouterr().err.startswith("calidet modelcard: error:")


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (
            ["simulate", "--profile", "kitti64", "--frames", "-1", "--out", "x"],
            "--frames: expected an integer of at least 1",
        ),
        (["simulate", "--profile", "kitti64", "--frames", "1", "--seed", "-5", "--out", "x"], "--seed"),
        (["evaluate", "--bundle", "b", "--data", "d", "--limit", "0"], "--limit"),
        (["serve", "--port", "99999"], "expected a port from 0 to 65535"),
        (["loadtest", "--frame", "f.bin", "--clients", "0"], "--clients: expected an integer of at least 1"),
        (["loadtest", "--frame", "f.bin", "--seconds", "nan"], "--seconds: expected a number of seconds"),
        (
            ["loadtest", "--frame", "f.bin", "--timeout", "0"],
            "--timeout: expected a number of seconds above 0",
        ),
        (
            ["detect", "--bag", "b", "--topic", "t", "--url", "u", "--out", "o", "--timeout", "-1"],
            "--timeout",
        ),
        (
            ["detect", "--bag", "b", "--topic", "t", "--url", "u", "--out", "o", "--max-points", "0"],
            "--max-points",
        ),
        (["show", "--profile", "kitti64", "--out", "x.png", "--scale", "1e6"], "1 to 40 pixels per metre"),
        (["export", "--checkpoint", "c.pt", "--out", "o", "--method", "bogus"], "invalid choice: 'bogus'"),
        (
            [
                "detect",
                "--bag",
                "b",
                "--topic",
                "t",
                "--bundle",
                "b",
                "--out",
                "o",
                "--score-threshold",
                "nan",
            ],
            "[0, 1]",
        ),
    ],
)
def test_nonsense_counts_ports_and_thresholds_are_refused_by_name(args, needle, capsys):
    with pytest.raises(SystemExit) as done:
        main(args)
    assert done.value.code == 2 and needle in capsys.readouterr().err


def test_a_bad_simulate_setting_exits_2_with_one_line(tmp_path, capsys):
    args = [
        "simulate",
        "--profile",
        "kitti64",
        "--frames",
        "1",
        "--out",
        str(tmp_path / "w"),
        "--set",
        "nope",
    ]
    assert main(args) == 2  # was SystemExit(str): exit 1
    assert capsys.readouterr().err.startswith("calidet simulate: error: --set 'nope'")


def test_modelcard_with_a_report_of_another_shape_is_one_line(default_bundle, tmp_path, capsys):
    import shutil

    default_bundle = shutil.copytree(default_bundle, tmp_path / "bundle")  # the card is written into it
    other = tmp_path / "other.json"
    other.write_text('{"not": "a calidet report"}')
    for extra in (["--report", f"x={other}"], ["--report", "no-equals-sign"]):
        assert main(["modelcard", "--bundle", str(default_bundle), *extra]) == 2
        err = capsys.readouterr().err
        assert err.startswith("calidet modelcard: error:") and "Traceback" not in err, err
    assert (default_bundle / "README.md").is_file()
