"""Fixtures of the browser test: the real release binary on loopback with the shipped model, and
headless Chromium (Debian's) driven through ChromeDriver with its network log on."""

import json
import os
import sys
import tempfile
from pathlib import Path

import pytest
from selenium import webdriver
from selenium.webdriver.chrome.service import Service

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests"))
import release_server  # noqa: E402

ARTIFACTS = Path(os.environ.get("BI3D_UI_ARTIFACTS", ROOT / "runs" / "ui-test"))
# the server's upload limit in these tests: above every sample pair, below what one test uploads
MAX_BODY = 4_000_000


@pytest.fixture(scope="session")
def server():
    """The server binary on 127.0.0.1 (a free port), CPU provider, shipped bundle."""
    with release_server.running(
            ["--grpc-addr", "off", "--warmup", "288x384", "--intra-threads", "2",
             "--max-body-bytes", str(MAX_BODY)], "ui", ready_s=180, log_filter="info,ort=warn") as (http, _):
        yield f"http://{http}"


@pytest.fixture(scope="session")
def downloads():
    d = Path(tempfile.mkdtemp(prefix="bi3d-ui-downloads-"))
    return d


@pytest.fixture(scope="session")
def browser(downloads):
    """Headless Chromium with the performance (network) log, downloads into `downloads`."""
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    opts = webdriver.ChromeOptions()
    opts.binary_location = os.environ.get("BI3D_CHROMIUM", "/usr/bin/chromium")
    profile = tempfile.mkdtemp(prefix="bi3d-ui-chromium-")
    for flag in ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                 "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--disable-extensions",
                 "--window-size=1360,1900", f"--user-data-dir={profile}"]:
        opts.add_argument(flag)
    opts.set_capability("goog:loggingPrefs", {"performance": "ALL", "browser": "ALL"})
    opts.add_experimental_option("prefs", {"download.default_directory": str(downloads),
                                           "download.prompt_for_download": False})
    service = Service(executable_path=os.environ.get("BI3D_CHROMEDRIVER", "/usr/bin/chromedriver"))
    driver = webdriver.Chrome(options=opts, service=service)
    driver.execute_cdp_cmd("Browser.setDownloadBehavior",
                           {"behavior": "allow", "downloadPath": str(downloads)})
    driver.set_script_timeout(60)
    yield driver
    driver.quit()


class NetworkLog:
    """Everything the browser sent and received, read from ChromeDriver's performance log (each
    read drains the log, so it is accumulated here)."""

    def __init__(self, driver):
        self.driver = driver
        self.sent = []       # (requestId, url, method, the URL of the document that sent it)
        self.received = {}   # requestId -> (url, status, headers with lower-case names)

    def update(self):
        for entry in self.driver.get_log("performance"):
            msg = json.loads(entry["message"])["message"]
            p = msg.get("params", {})
            if msg["method"] == "Network.requestWillBeSent":
                self.sent.append((p["requestId"], p["request"]["url"], p["request"]["method"],
                                  p.get("documentURL", "")))
            elif msg["method"] == "Network.responseReceived":
                r = p["response"]
                self.received[p["requestId"]] = (
                    r["url"], r["status"], {k.lower(): v for k, v in r["headers"].items()})
        return self

    def last_depth_response(self):
        """The headers of the last POST /depth the page sent (the one it shows)."""
        self.update()
        posts = [rid for rid, url, method, _ in self.sent if "/depth?" in url and method == "POST"]
        assert posts, "the page sent no POST /depth"
        assert posts[-1] in self.received, "the last POST /depth has no response"
        return self.received[posts[-1]]


@pytest.fixture(scope="session")
def network(browser):
    return NetworkLog(browser)
