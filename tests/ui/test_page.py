"""The page at GET /, driven in headless Chromium as a person would use it: pick a pair, drag the
fence, switch modes, give a calibration, download, and get readable errors. Screenshots go to
runs/ui-test/ (BI3D_UI_ARTIFACTS)."""

import time
from pathlib import Path

import pytest
from selenium.webdriver.common.by import By
from selenium.webdriver.common.keys import Keys
from selenium.webdriver.support.ui import WebDriverWait

from conftest import ARTIFACTS, MAX_BODY, ROOT

PAIR = ROOT / "tests" / "data" / "middlebury2001_tsukuba"
OTHER = ROOT / "tests" / "data" / "middlebury2001_venus"


def by_id(driver, id_):
    return driver.find_element(By.ID, id_)


def text(driver, id_):
    return by_id(driver, id_).text.strip()


def shot(driver, name):
    driver.save_screenshot(str(ARTIFACTS / f"{name}.png"))


def seq(driver):
    """The number of the request whose answer the page shows (0: none yet)."""
    return int(by_id(driver, "result").get_attribute("data-seq") or 0)


def wait_answer(driver, after, timeout=120, **want):
    """Waits for an answer newer than request `after`, shown and loaded, whose data attributes
    (mode, planes) equal `want`; returns its request number."""

    def shown(d):
        img = by_id(d, "result")
        if seq(d) <= after or not d.execute_script(
                "const i = arguments[0]; return i.complete && i.naturalWidth > 0"
                " && !i.classList.contains('stale')", img):
            return False
        return all(img.get_attribute(f"data-{k}") == v for k, v in want.items())

    try:
        WebDriverWait(driver, timeout, poll_frequency=0.1).until(shown)
    except Exception:
        shot(driver, "timeout")
        raise AssertionError(
            f"no answer after request {after} with {want}: status {text(driver, 'status')!r}, "
            f"error {text(driver, 'error')!r}, shown {by_id(driver, 'result').get_attribute('outerHTML')[:300]}")
    return seq(driver)


def wait_error(driver, timeout=60):
    WebDriverWait(driver, timeout, poll_frequency=0.1).until(
        lambda d: by_id(d, "error").is_displayed() and text(d, "error"))
    return text(driver, "error")


def picture(driver):
    """The shown answer: a digest of its bytes, its size, and the fraction of reddish pixels (the
    fence overlay tints closer pixels red)."""
    return driver.execute_async_script("""
        const done = arguments[arguments.length - 1];
        const img = document.getElementById('result');
        // read through a canvas: the page's CSP (connect-src 'self') does not let it fetch blob: URLs
        const c = document.createElement('canvas');
        c.width = img.naturalWidth; c.height = img.naturalHeight;
        const g = c.getContext('2d');
        g.drawImage(img, 0, 0);
        const px = g.getImageData(0, 0, c.width, c.height).data;
        let red = 0;
        for (let i = 0; i < px.length; i += 4) if (px[i] > px[i + 2] + 40) red += 1;
        crypto.subtle.digest('SHA-256', px).then((h) => done({
          hash: Array.from(new Uint8Array(h)).map((b) => b.toString(16).padStart(2, '0')).join(''),
          width: c.width, height: c.height, red: red / (c.width * c.height),
        }), (e) => done({error: String(e)}));
    """)


def choose_mode(driver, name):
    driver.find_element(By.CSS_SELECTOR, f"input[name=mode][value={name}]").click()


def press(driver, id_, key, times):
    el = by_id(driver, id_)
    for _ in range(times):
        el.send_keys(key)


def upload(driver, left, right):
    by_id(driver, "left-file").send_keys(str(left))
    by_id(driver, "right-file").send_keys(str(right))


def shown_ms(driver, id_):
    return text(driver, id_).removesuffix(" ms")


def test_the_page_loads_a_sample_pair_and_answers(browser, server, network):
    browser.get(f"{server}/")
    wait_answer(browser, 0, mode="binary")
    assert "bi3d-small-synth" in text(browser, "model-info")
    assert browser.execute_script(
        "return document.getElementById('left-view').naturalWidth") == 384
    options = [o.get_attribute("value")
               for o in by_id(browser, "sample").find_elements(By.TAG_NAME, "option")]
    assert "middlebury2001_tsukuba" in options and len(options) >= 4
    # the page carries no inline script for the CSP to block
    assert browser.execute_script("return document.querySelectorAll('script:not([src])').length") == 0
    shot(browser, "01-sample")


def test_the_fence_slider_moves_the_mask_at_the_cost_of_one_plane(browser, server, network):
    before = seq(browser)
    upload(browser, PAIR / "left.png", PAIR / "right.png")
    n = wait_answer(browser, before, mode="binary")
    first_plane = int(by_id(browser, "fence").get_attribute("value"))
    _, status, headers = network.last_depth_response()
    assert status == 200 and headers["x-bi3d-planes"] == str(first_plane)
    first = picture(browser)
    assert first.get("width") == 384 and first.get("height") == 288, first
    shot(browser, "02-binary-uploaded")

    sent_before = len(network.update().sent)
    press(browser, "fence", Keys.ARROW_RIGHT, 3)  # three plane steps farther out... in disparity
    moved = int(by_id(browser, "fence").get_attribute("value"))
    assert moved > first_plane
    wait_answer(browser, n, mode="binary", planes=str(moved))
    url, status, headers = network.last_depth_response()
    assert status == 200 and f"disparity={moved}" in url
    # what the page shows is what the API answered
    assert headers["x-bi3d-planes"] == str(moved)
    assert f"at {moved} px" in text(browser, "result-caption")
    assert text(browser, "cost-planes") == str(moved)
    assert text(browser, "cost-planes-count") == "1"
    for cell, header in [("cost-decode", "decode"), ("cost-featnet", "featnet"),
                         ("cost-planes-ms", "planes"), ("cost-head", "head"),
                         ("cost-encode", "encode"), ("cost-queue", "queue"),
                         ("cost-total", "total")]:
        assert shown_ms(browser, cell) == headers[f"x-bi3d-{header}-ms"], cell
    # the slider's moves were debounced: at most one request per key press
    assert len(network.update().sent) - sent_before <= 3
    second = picture(browser)
    assert second["hash"] != first["hash"], "the mask did not change"
    # a farther fence in disparity is a nearer distance: fewer pixels are closer than it
    assert second["red"] < first["red"], (first, second)
    shot(browser, "03-binary-moved")


def test_small_pairs_can_run_upsampled(browser, server, network):
    # tsukuba is the uploaded pair; binary mode, the fence where the previous test left it
    from selenium.webdriver.support.ui import Select

    assert by_id(browser, "controls-upscale").is_displayed()
    before = picture(browser)
    n = seq(browser)
    Select(by_id(browser, "upscale")).select_by_value("auto")
    n = wait_answer(browser, n, mode="binary")
    url, status, headers = network.last_depth_response()
    assert status == 200 and "upscale=auto" in url
    assert headers["x-bi3d-upscale"] == "2"  # 384x288 is small: the model's rule runs it at 2x
    assert "upsampled 2×" in text(browser, "result-caption")
    after = picture(browser)
    assert (after["width"], after["height"]) == (384, 288) and after["hash"] != before["hash"]
    # the model's largest factor is offered, larger ones are not
    options = {o.get_attribute("value"): o.is_enabled()
               for o in by_id(browser, "upscale").find_elements(By.TAG_NAME, "option")}
    assert options == {"1": True, "auto": True, "2": True, "3": True}, options
    shot(browser, "03b-binary-upscaled")
    Select(by_id(browser, "upscale")).select_by_value("1")
    wait_answer(browser, n, mode="binary")
    _, _, headers = network.last_depth_response()
    assert headers["x-bi3d-upscale"] == "1"
    # selective and full run at the input's size: no control there
    choose_mode(browser, "full")
    assert not by_id(browser, "controls-upscale").is_displayed()
    choose_mode(browser, "binary")


def test_a_latency_budget_is_sent_and_reported(browser, server, network):
    # binary on tsukuba with upscale=auto (2x); the budget box sends budget_ms
    from selenium.webdriver.support.ui import Select

    Select(by_id(browser, "upscale")).select_by_value("auto")
    n = wait_answer(browser, seq(browser), mode="binary")
    assert not by_id(browser, "cost-budget-row").is_displayed()
    box = by_id(browser, "budget")
    # far below any answer: the server's refusal, with its prediction, shown as the error
    box.send_keys("1", Keys.ENTER)
    message = wait_error(browser)
    url, status, _ = network.last_depth_response()
    assert status == 422 and "budget_ms=1" in url, (status, url)
    assert "budget_too_small" in message and "predicted minimum" in message, message
    # a generous one: answered at 2x with every plane, and the cost table says so (clearing the box
    # may send a request of its own first: wait for the budgeted answer)
    box.clear()
    box.send_keys("60000", Keys.ENTER)
    WebDriverWait(browser, 120, poll_frequency=0.1).until(
        lambda d: by_id(d, "cost-budget-row").is_displayed()
        and text(d, "cost-budget").startswith("60000 ms"))
    n = wait_answer(browser, n, mode="binary")
    _, status, headers = network.last_depth_response()
    assert status == 200 and headers["x-bi3d-budget-ms"] == "60000"
    assert not by_id(browser, "error").is_displayed()
    row = text(browser, "cost-budget")
    assert row.startswith("60000 ms: 1 of 1 planes, 2× of 2×; predicted "), row
    shot(browser, "03c-binary-budget")
    # emptied: no budget sent, no row
    box.clear()
    Select(by_id(browser, "upscale")).select_by_value("1")

    def settled(d):
        if by_id(d, "cost-budget-row").is_displayed():
            return False
        try:
            url, _, headers = network.last_depth_response()
        except AssertionError:  # still in flight
            return False
        return "budget_ms" not in url and headers.get("x-bi3d-upscale") == "1"

    WebDriverWait(browser, 120, poll_frequency=0.2).until(settled)
    wait_answer(browser, n, mode="binary")
    assert "x-bi3d-budget-ms" not in network.last_depth_response()[2]


def test_quantized_selective_and_full_show_pictures_and_legends(browser, server, network):
    n = seq(browser)
    choose_mode(browser, "quantized")
    n = wait_answer(browser, n, mode="quantized")
    _, _, headers = network.last_depth_response()
    planes = headers["x-bi3d-planes"].split(",")
    assert len(planes) == int(by_id(browser, "levels").get_attribute("value")) - 1
    items = browser.find_elements(By.CSS_SELECTOR, "#legend .item")
    assert len(items) == len(planes) + 1
    assert f"{planes[-1]} px and closer" in items[0].text
    assert "farther than every plane" in items[-1].text
    assert picture(browser)["width"] == 384
    shot(browser, "04-quantized")

    press(browser, "levels", Keys.ARROW_LEFT, 4)
    levels = int(by_id(browser, "levels").get_attribute("value"))
    n = wait_answer(browser, n, mode="quantized")
    WebDriverWait(browser, 60).until(
        lambda d: len(d.find_elements(By.CSS_SELECTOR, "#legend .item")) == levels)
    # the levels spread over a narrower span: the page sends the planes themselves
    press(browser, "levels-top", Keys.HOME, 1)
    press(browser, "levels-top", Keys.ARROW_RIGHT, 6)
    top = int(by_id(browser, "levels-top").get_attribute("value"))
    want = sorted({max(3, round(top * k / levels / 3) * 3) for k in range(1, levels)})
    n = wait_answer(browser, n, mode="quantized", planes=",".join(map(str, want)))
    url, _, headers = network.last_depth_response()
    assert "planes=" in url and "levels=" not in url, url
    assert len(browser.find_elements(By.CSS_SELECTOR, "#legend .item")) == len(want) + 1
    shot(browser, "04b-quantized-narrow")

    choose_mode(browser, "selective")
    n = wait_answer(browser, n, mode="selective")
    _, _, headers = network.last_depth_response()
    lo, hi = headers["x-bi3d-range"].split(",")
    assert f"[{lo}, {hi}] px" in text(browser, "result-caption")
    assert browser.find_elements(By.CSS_SELECTOR, "#legend canvas")
    legend = text(browser, "legend")
    assert "closer than the range" in legend and "farther than the range" in legend
    clo, chi = (float(x) for x in headers["x-bi3d-color-range"].split(","))
    assert f"{clo:.1f} px" in legend and f"{chi:.1f} px" in legend
    shot(browser, "05-selective")

    # the two handles never cross
    press(browser, "sel-min", Keys.END, 1)
    assert int(by_id(browser, "sel-min").get_attribute("value")) < int(
        by_id(browser, "sel-max").get_attribute("value"))
    n = wait_answer(browser, n, mode="selective")

    choose_mode(browser, "full")
    n = wait_answer(browser, n, timeout=180, mode="full")
    _, _, headers = network.last_depth_response()
    assert len(headers["x-bi3d-planes"].split(",")) > 30
    clo, chi = (float(x) for x in headers["x-bi3d-color-range"].split(","))
    assert f"{clo:.1f} px" in text(browser, "legend")
    shot(browser, "06-full")


def test_the_uncertainty_view_and_its_bound(browser, server, network):
    n = seq(browser)
    choose_mode(browser, "selective")
    n = wait_answer(browser, n, mode="selective")
    # the test before left the range at the far end, where no pixel is inside: back to its start
    press(browser, "sel-min", Keys.HOME, 1)
    n = wait_answer(browser, n, mode="selective")
    # each pixel's σ through the colour ramp, with its scale
    by_id(browser, "view").send_keys("uncertainty σ (px)")
    n = wait_answer(browser, n, mode="selective", view="uncertainty")
    url, _, headers = network.last_depth_response()
    assert "format=uncertainty" in url, url
    assert "uncertainty σ (px)" in text(browser, "legend") and "px and above" in text(browser, "legend")
    assert picture(browser)["width"] == 384
    shot(browser, "05b-uncertainty")
    # the bound hides the uncertain pixels and the page says how many it kept
    press(browser, "max-sigma", Keys.HOME, 1)
    press(browser, "max-sigma", Keys.ARROW_RIGHT, 4)
    assert text(browser, "max-sigma-value") == "0.5 px"
    by_id(browser, "view").send_keys("depth (default)")
    n = wait_answer(browser, n, mode="selective", view="depth")
    url, _, headers = network.last_depth_response()
    assert "max_uncertainty_px=0.5" in url, url
    kept = float(headers["x-bi3d-density"])
    assert 0 < kept < 1
    assert f"{100 * kept:.1f} % kept" in text(browser, "cost-density")
    shot(browser, "05c-uncertainty-bound")
    press(browser, "max-sigma", Keys.END, 1)
    assert text(browser, "max-sigma-value").startswith("off")
    n = wait_answer(browser, n, mode="selective")
    url, _, _ = network.last_depth_response()
    assert "max_uncertainty_px" not in url, url


def test_a_calibration_puts_the_fence_in_metres_and_downloads_work(browser, server, network,
                                                                    downloads):
    n = seq(browser)
    choose_mode(browser, "binary")
    n = wait_answer(browser, n, mode="binary")
    by_id(browser, "focal").send_keys("615")
    by_id(browser, "baseline").send_keys("0.16", Keys.TAB)
    WebDriverWait(browser, 10).until(lambda d: " m (" in text(d, "fence-value"))
    n = wait_answer(browser, n, mode="binary")
    url, status, headers = network.last_depth_response()
    assert status == 200 and "depth_m=" in url and "focal_px=615" in url
    plane = headers["x-bi3d-planes"]
    assert f"at {plane} px (" in text(browser, "result-caption")
    shot(browser, "07-binary-metres")

    choose_mode(browser, "quantized")
    wait_answer(browser, n, mode="quantized")
    buttons = {b.text: b for b in browser.find_elements(By.CSS_SELECTOR, "#downloads button")}
    assert "depth NPY (m)" in buttons and "point cloud PLY" in buttons
    buttons["disparity NPY"].click()
    deadline = time.time() + 60
    while True:
        done = [p for p in downloads.glob("*.npy")]
        if done:
            break
        assert time.time() < deadline, "the download did not arrive"
        time.sleep(0.2)
    time.sleep(0.5)
    data = done[0].read_bytes()
    assert data[:6] == b"\x93NUMPY" and b"(288, 384)" in data[:128], data[:128]
    assert "quantized" in done[0].name


def test_api_errors_appear_as_readable_messages(browser, server, network, tmp_path):
    n = seq(browser)
    choose_mode(browser, "binary")
    wait_answer(browser, n, mode="binary")
    junk = tmp_path / "notes.png"
    junk.write_text("these are my notes, not a picture\n")
    by_id(browser, "left-file").send_keys(str(junk))
    message = wait_error(browser)
    assert "not_an_image" in message and "left" in message, message
    shot(browser, "08-error-not-an-image")

    upload(browser, PAIR / "left.png", OTHER / "right.png")
    WebDriverWait(browser, 60).until(lambda d: "size_mismatch" in text(d, "error"))
    assert "384" in text(browser, "error")

    # a pair over the server's upload limit is not sent: the page says why at once
    big = tmp_path / "big.png"
    big.write_bytes(b"\x89PNG" + bytes(MAX_BODY))
    sent = len(network.update().sent)
    upload(browser, PAIR / "left.png", big)
    WebDriverWait(browser, 30).until(lambda d: "upload limit" in text(d, "error"))
    assert "--max-body-bytes" in text(browser, "error")
    assert not [u for _, u, _, _ in network.update().sent[sent:] if "/depth?" in u]

    # a good pair clears the message
    n = seq(browser)
    upload(browser, PAIR / "left.png", PAIR / "right.png")
    wait_answer(browser, n, mode="binary")
    assert not by_id(browser, "error").is_displayed()


def test_the_page_talks_to_no_host_but_its_own(browser, server, network):
    network.update()
    def own(url):
        return url.startswith(f"{server}/") or url.startswith("blob:") or url.startswith("data:")

    page = [(url, doc) for _, url, _, doc in network.sent if doc.startswith(f"{server}/")]
    assert len(page) > 10
    # everything the page asked for came from its own origin ...
    assert all(own(url) for url, _ in page), [u for u, _ in page if not own(u)]
    # ... and nothing in the browser went to another host over the network (its own start page
    # loads chrome:// resources, which never leave the browser)
    network_urls = [url for _, url, _, _ in network.sent if url.split(":")[0] in
                    ("http", "https", "ws", "wss")]
    assert all(own(url) for url in network_urls), [u for u in network_urls if not own(u)]
    # the policy is in force: the page's own origin cannot reach another host
    outcome = browser.execute_async_script("""
        const done = arguments[arguments.length - 1];
        fetch('http://192.0.2.1/probe').then(() => done('fetched'), (e) => done('blocked: ' + e));
    """)
    assert outcome.startswith("blocked"), outcome
    console = " ".join(e["message"] for e in browser.get_log("browser"))
    assert "Content Security Policy" in console, console[:2000]
    page = [r for r in network.received.values() if r[0] == f"{server}/"]
    assert page and "default-src 'none'" in page[-1][2]["content-security-policy"]


def test_a_readme_picture_of_the_synthetic_pair(browser, server, network):
    """The README's screenshot: the FlyingThings3D sample in quantized mode."""
    from selenium.webdriver.support.ui import Select

    n = seq(browser)
    by_id(browser, "focal").clear()
    by_id(browser, "baseline").clear()
    by_id(browser, "baseline").send_keys(Keys.TAB)
    Select(by_id(browser, "sample")).select_by_value("flyingthings3d_TRAIN_A_0000_0006")
    choose_mode(browser, "quantized")
    press(browser, "levels-top", Keys.END, 1)
    press(browser, "levels", Keys.ARROW_RIGHT, 4)
    n = wait_answer(browser, n, mode="quantized")
    WebDriverWait(browser, 120).until(lambda d: int(d.find_element(By.ID, "result").get_attribute(
        "data-seq")) == d.execute_script("return document.querySelector('#history li').value")
        and picture(d)["width"] == 960)
    assert picture(browser)["width"] == 960
    shot(browser, "09-readme")
