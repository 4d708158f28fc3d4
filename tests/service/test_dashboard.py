"""/ui in a real headless browser (Debian's chromium + chromium-driver through selenium) against the
real service: a scan uploaded gives its bird's-eye view with boxes and 95 % ellipses, the active
calibration's reliability diagram and per-variable ECE show, rollback needs the token and works; the
screenshot holds the drawing (red boxes, blue ellipses and curve). CALIDET_UI_SCREENSHOT=path keeps it."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import httpx
import numpy as np
import pytest

webdriver = pytest.importorskip("selenium.webdriver")
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402

from calidet.client import Client  # noqa: E402
from detector.sim.generate import simulate_frame  # noqa: E402
from service.launch import ServiceProcess  # noqa: E402

from .helpers import TOKEN  # noqa: E402

CHROMIUM, DRIVER = shutil.which("chromium"), shutil.which("chromedriver")
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not (CHROMIUM and DRIVER), reason="needs chromium and chromium-driver (apt)"),
]


@pytest.fixture(scope="module")
def service(default_bundle, tmp_path_factory):
    with ServiceProcess(default_bundle, tmp_path_factory.mktemp("state"), max_points="300000") as svc:
        frames = [simulate_frame("nuscenes32", 91, i) for i in range(8)]
        labels = {
            "frames": [
                {
                    "boxes": [
                        {"class": o.type, "box": b.tolist()} for o, b in zip(f.labels, f.boxes, strict=True)
                    ]
                }
                for f in frames
            ]
        }
        with Client(svc.url, token=TOKEN) as c:
            assert (
                c.recalibrate([f.scan.points for f in frames], labels=labels, force=True, holdout=0.5).version
                == 1
            )
        yield svc


@pytest.fixture(scope="module")
def browser():
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1400,1000"):
        opts.add_argument(arg)
    drv = webdriver.Chrome(service=webdriver.ChromeService(executable_path=DRIVER), options=opts)
    yield drv
    drv.quit()


def _canvas_pixels(browser, canvas: str, rule: str) -> int:
    return browser.execute_script(
        f"""const c = document.getElementById('{canvas}'), d = c.getContext('2d')
              .getImageData(0, 0, c.width, c.height).data;
            let n = 0; for (let i = 0; i < d.length; i += 4) {{ const r = d[i], g = d[i+1], b = d[i+2];
              if ({rule}) n++; }} return n;"""
    )


RED = "r > 200 && g < 120 && b < 120"
BLUE = "b > 200 && r < 140"


def test_dashboard_in_headless_chromium(service, browser, tmp_path):
    scan = tmp_path / "scan.bin"
    scan.write_bytes(simulate_frame("kitti64", 123, 0).scan.points.tobytes())
    wait = WebDriverWait(browser, 60)
    browser.get(service.url + "/ui")
    status = browser.find_element(By.ID, "cal-status")
    wait.until(lambda _: status.get_attribute("data-version") == "1")
    rows = browser.find_elements(By.CSS_SELECTOR, "#ece tbody tr")
    assert len(rows) >= 7 and rows[0].text.split()[0] == "cls", [r.text for r in rows]
    assert "lineage: 1 \u2190 0" in browser.find_element(By.ID, "lineage").text
    assert _canvas_pixels(browser, "reliability", BLUE) > 50  # the "after" curve

    gray = "r > 60 && r === g && g === b"
    blank = _canvas_pixels(browser, "bev", gray)
    browser.find_element(By.ID, "scan").send_keys(str(scan))
    scan_status = browser.find_element(By.ID, "scan-status")
    wait.until(lambda _: scan_status.get_attribute("data-detections") is not None)
    n = int(scan_status.get_attribute("data-detections"))
    want = httpx.post(
        service.url + "/v1/detect",
        content=scan.read_bytes(),
        params={"score_threshold": 0.3},
        headers={"Content-Type": "application/octet-stream"},
    ).json()["frames"][0]["detections"]
    assert n == len(want) >= 3 and f"{n} detections" in scan_status.text
    assert _canvas_pixels(browser, "bev", RED) > 40 * n  # box outlines
    # the points: thousands of gray pixels where the empty canvas had next to none (the count depends on
    # the scene, ~10 k for this frame)
    assert _canvas_pixels(browser, "bev", gray) > max(5_000, 50 * blank)
    assert _canvas_pixels(browser, "bev", "b > 200 && r < 120 && g > 150") > 10 * n  # 95 % ellipses

    shot = tmp_path / "ui.png"
    assert browser.save_screenshot(str(shot))
    from matplotlib.image import imread

    img = (imread(shot)[..., :3] * 255).astype(int)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    assert np.count_nonzero((r > 200) & (g < 120) & (b < 120)) > 40 * n  # boxes in the screenshot
    assert np.count_nonzero((b > 200) & (r < 140) & (g < 160)) > 50  # the reliability curve
    if os.environ.get("CALIDET_UI_SCREENSHOT"):
        shutil.copy(shot, Path(os.environ["CALIDET_UI_SCREENSHOT"]))

    browser.find_element(By.ID, "activate-0").click()  # no token: refused, shown
    admin = browser.find_element(By.ID, "admin-status")
    wait.until(lambda _: "unauthorized" in admin.text)
    assert httpx.get(service.url + "/v1/calibration").json()["version"] == 1
    browser.find_element(By.ID, "token").send_keys(TOKEN)
    browser.find_element(By.ID, "activate-0").click()
    wait.until(lambda _: status.get_attribute("data-version") == "0")
    assert httpx.get(service.url + "/v1/calibration").json()["version"] == 0
    assert browser.find_element(By.ID, "activate-1").text == "activate"
    assert httpx.get(service.url + "/ui/nothing.js").status_code == 404
