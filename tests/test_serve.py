"""`dvm serve`: the answers of the web service, its refusals, its queue, and a load test on loopback."""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from dvmcli.cli import cli
from dvmcli.errors import InputError
from tests.test_features import needs_wheels

starlette = pytest.importorskip("starlette", reason="dvm serve needs starlette (a dependency)")
pytest.importorskip("httpx", reason="the service's tests need httpx (the test extra)")
from starlette.testclient import TestClient  # noqa: E402

from dvmcli.serve.app import ServeConfig, create_app  # noqa: E402

MUG = Path(__file__).resolve().parents[1] / "examples" / "mug"
MUG_FIELDS = {"K": (MUG / "K.json").read_text(), "bbox": "[99,65,209,191]", "ref_bbox": "94,64,217,190",
              "prompt": "mug"}  # fmt: skip


def mug_files() -> dict:
    return {"ref": ("ref.png", (MUG / "ref.png").read_bytes(), "image/png"),
            "query": ("query.png", (MUG / "query.png").read_bytes(), "image/png")}  # fmt: skip


class Never:
    """An estimator for tests of what is refused before any estimate."""

    class rotation:  # noqa: N801  (the attributes /v1/info reads)
        name, weights_name, sha256 = "never", None, None

    def __call__(self, *a, **kw):
        raise AssertionError("the estimator should not have run")


@pytest.fixture(scope="module")
def estimator():
    from dvmcli.api import Estimator

    return Estimator.from_pretrained()


@needs_wheels
def test_the_mug_is_answered_as_dvm_estimate_answers_it(estimator):
    with TestClient(create_app(lambda: estimator)) as client:
        r = client.post("/v1/estimate", files=mug_files(), data={**MUG_FIELDS, "overlay": "true"})
        assert r.status_code == 200, r.text
        d = r.json()
        assert client.get("/healthz").json() == {"status": "ok"}
        assert client.get("/v1/info").json()["estimator"]["rotation"] == "fused"
    args = ["estimate", str(MUG / "ref.png"), str(MUG / "query.png"), "--K", str(MUG / "K.json"),
            "--bbox", "99,65,209,191", "--ref-bbox", "94,64,217,190", "--prompt", "mug"]  # fmt: skip
    cli_out = json.loads(CliRunner().invoke(cli, args).stdout)
    np.testing.assert_allclose(d["rotation"]["matrix"], cli_out["rotation"]["matrix"], atol=1e-6)
    assert d["ref"] == "ref.png" and d["query"] == "query.png" and d["bbox"]["source"] == "given"
    png = Image.open(io.BytesIO(base64.b64decode(d.pop("overlay_png_base64"))))
    assert png.format == "PNG" and png.width > png.height > 100
    from dvmcli.io.results import validate_result

    validate_result(d)


def _corrupt_png() -> bytes:
    return (MUG / "ref.png").read_bytes()[:300]


BAD = [
    ({"ref": ("ref.txt", b"not an image", "text/plain")}, {}, "ref", "not a readable image"),
    ({"ref": ("ref.png", b"", "image/png")}, {}, "ref", "empty"),
    ({"query": ("query.png", _corrupt_png(), "image/png")}, {}, "query", "cannot decode"),
    ({}, {"K": "[[300, 0, 160], [0, 300]]"}, "K", "K"),
    ({}, {"K": "/etc/passwd"}, "K", "not valid JSON"),
    ({}, {"K": '"/etc/passwd"'}, "K", "expected a 3x3 matrix"),
    ({}, {"bbox": "[99, 65, 20, 191]"}, "bbox", "inverted"),
    ({}, {"ref_bbox": "1,2,3"}, "ref_bbox", "4 numbers"),
    ({}, {"ref_rotation": '"R.json"'}, "ref_rotation", "3x3"),
    ({}, {"ref_rotation": "[[1, 0, 0], [0, 1, 0], [0, 0, -1]]"}, "ref_rotation", "not a rotation"),
    ({}, {"ref_depth": "far"}, "ref_depth", "number"),
    ({}, {"overlay": "maybe"}, "overlay", "true or false"),
    ({}, {"colour": "red"}, "colour", "unknown field"),
]


@pytest.mark.parametrize("files, data, field, message", BAD, ids=[f"{b[2]}-{i}" for i, b in enumerate(BAD)])
def test_bad_input_gets_a_4xx_naming_the_field(files, data, field, message):
    with TestClient(create_app(Never)) as client:
        r = client.post("/v1/estimate", files={**mug_files(), **files}, data=data)
    assert r.status_code == 400, r.text
    assert r.json()["field"] == field and message in r.json()["error"]


def test_what_is_not_a_pair_is_refused_without_a_traceback():
    with TestClient(
        create_app(Never, ServeConfig(max_upload_bytes=50_000)), raise_server_exceptions=False
    ) as c:
        assert c.post("/v1/estimate", files=mug_files()).status_code == 413  # over the limit
        only = {"ref": mug_files()["ref"], "query": ("q.png", b"x" * 100, "image/png")}
        assert c.post("/v1/estimate", files={"ref": only["ref"]}).status_code == 413  # still over: one image
        r = c.post("/v1/estimate", json={"ref": "ref.png"})
        assert r.status_code == 415 and "multipart" in r.json()["error"]
        small = {"ref": ("r.png", _png(32), "image/png")}
        r = c.post("/v1/estimate", files=small)
        assert r.status_code == 400 and r.json()["field"] == "query"
        r = c.get("/v1/nothing")
        assert r.status_code == 404 and "no such endpoint" in r.json()["error"]
        assert c.get("/v1/estimate").status_code == 405
        assert "/v1/estimate" in c.get("/openapi.json").json()["paths"]
        assert "multipart" in c.get("/docs").text or "ref" in c.get("/docs").text
        page = c.get("/").text
        assert "<form" in page and "http" not in page.split("<script>")[1]  # nothing loads from outside


def _png(side: int) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.random.default_rng(side).integers(0, 255, (side, side, 3), np.uint8)).save(buf, "PNG")
    return buf.getvalue()


def test_a_token_is_required_where_one_is_set():
    with TestClient(create_app(Never, ServeConfig(token="s3cret"))) as client:
        assert client.get("/healthz").status_code == 200  # liveness stays open
        r = client.get("/v1/info")
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        assert client.get("/v1/info", headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert client.post("/v1/estimate", files=mug_files()).status_code == 401
    with pytest.raises(ValueError, match="token"):
        ServeConfig(token=" ")
    out = CliRunner().invoke(cli, ["serve", "--host", "0.0.0.0"], env={"DVM_TOKEN": ""})
    assert out.exit_code == 2 and "--token" in out.output


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Slow:
    """Holds each estimate until released: a busy estimator."""

    rotation = Never.rotation

    def __init__(self) -> None:
        self.started, self.release = threading.Event(), threading.Event()

    def __call__(self, *a, **kw):
        self.started.set()
        self.release.wait(30)
        raise InputError("released")


def test_a_full_queue_answers_503_with_retry_after_and_the_server_stays_up():
    import httpx
    import uvicorn

    slow = Slow()
    port = _free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(lambda: slow, ServeConfig(queue_size=0)),
                                           host="127.0.0.1", port=port, log_level="error"))  # fmt: skip
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(100):
            try:
                if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.05)
        with ThreadPoolExecutor(1) as pool:
            first = pool.submit(httpx.post, f"{url}/v1/estimate", files=mug_files(), timeout=30)
            assert slow.started.wait(10)
            busy = httpx.post(f"{url}/v1/estimate", files=mug_files(), timeout=10)
            assert busy.status_code == 503 and busy.headers["retry-after"] == "2"
            slow.release.set()
            assert first.result().status_code == 400  # the held estimate ended (as a refusal)
        assert httpx.get(f"{url}/healthz", timeout=5).json() == {"status": "ok"}
    finally:
        slow.release.set()
        server.should_exit = True
        thread.join(10)


def _rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


@needs_wheels
@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads memory from /proc (Linux)")
def test_load_on_loopback_every_request_answered_and_memory_flat(estimator):
    """200 requests from 8 clients, good pairs and bad inputs mixed, against `dvm serve`."""
    import httpx

    box, ref_box = (99, 65, 209, 191), (94, 64, 217, 190)
    expected = estimator(str(MUG / "ref.png"), str(MUG / "query.png"), K=str(MUG / "K.json"), bbox=box,
                         ref_bbox=ref_box, prompt="mug").delta_R  # fmt: skip
    port = _free_port()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "dvmcli", "serve", "--port", str(port), "--queue", "16"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{url}/healthz", timeout=1).json()["status"] == "ok":
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        else:
            pytest.fail("dvm serve did not come up: " + proc.stderr.read().decode()[-2000:])
        bad = [({"ref": ("r.png", b"nope", "image/png")}, {}), ({}, {"bbox": "[1,2]"}),
               ({}, {"K": "/etc/hosts"}), ({}, {"unknown": "1"})]  # fmt: skip

        def one(i: int):
            kind = "good" if i % 5 == 0 else "bad"
            files, data = ({}, MUG_FIELDS) if kind == "good" else bad[i % len(bad)]
            r = httpx.post(f"{url}/v1/estimate", files={**mug_files(), **files},
                           data={**MUG_FIELDS, **data}, timeout=60)  # fmt: skip
            return kind, r.status_code, r.json()

        with ThreadPoolExecutor(8) as pool:
            warm = list(pool.map(one, range(40)))
            before = _rss_kb(proc.pid)
            rest = list(pool.map(one, range(40, 200)))
        after = _rss_kb(proc.pid)
        answers = warm + rest
        assert len(answers) == 200
        good = [d for k, s, d in answers if k == "good"]
        assert len(good) == 40 and all(s == 200 for k, s, _ in answers if k == "good")
        for d in good:
            np.testing.assert_allclose(d["rotation"]["matrix"], expected, atol=1e-6)
        assert all(400 <= s < 500 and d["error"] for k, s, d in answers if k == "bad")
        assert after - before < 150_000, f"memory grew {after - before} kB over 160 requests"
    finally:
        proc.terminate()
        proc.wait(20)


def _browser():
    try:
        import selenium  # noqa: F401
    except ImportError:
        return None
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if shutil.which(name) and shutil.which("chromedriver"):
            return name
    return None


@needs_wheels
@pytest.mark.slow
@pytest.mark.skipif(
    _browser() is None, reason="needs selenium, Chromium and chromedriver (Debian's packages)"
)
def test_the_page_shows_the_overlay_in_a_real_browser(tmp_path):
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "dvmcli", "serve", "--port", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    opts = Options()
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1200,1400"):
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=opts)
    try:
        import httpx

        for _ in range(600):
            try:
                if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).json()["status"] == "ok":
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        driver.get(f"http://127.0.0.1:{port}/")
        driver.find_element(By.ID, "ref").send_keys(str(MUG / "ref.png"))
        driver.find_element(By.ID, "query").send_keys(str(MUG / "query.png"))
        driver.find_element(By.ID, "bbox").send_keys("99,65,209,191")
        driver.find_element(By.ID, "ref_bbox").send_keys("94,64,217,190")
        driver.find_element(By.ID, "K").send_keys("300,300,160,120")
        driver.find_element(By.ID, "go").click()
        WebDriverWait(driver, 120).until(lambda d: d.find_elements(By.ID, "angle"))
        angle = float(driver.find_element(By.ID, "angle").text)
        assert 0 < angle < 180
        assert driver.find_element(By.ID, "overlay").get_attribute("src").startswith("data:image/png;base64,")
        driver.save_screenshot(str(tmp_path / "page.png"))
    finally:
        driver.quit()
        proc.terminate()
        proc.wait(20)


def test_the_upload_limit_is_counted_while_reading_without_a_content_length():
    def body():  # streamed: no Content-Length for the limit to read up front
        yield b'--x\r\nContent-Disposition: form-data; name="ref"; filename="r.png"\r\n\r\n'
        for _ in range(20):
            yield b"\0" * 10_000

    with TestClient(create_app(Never, ServeConfig(max_upload_bytes=50_000))) as client:
        r = client.post(
            "/v1/estimate", content=body(), headers={"content-type": "multipart/form-data; boundary=x"}
        )
        assert r.status_code == 413 and "limit" in r.json()["error"]
        assert client.get("/healthz").status_code == 200
