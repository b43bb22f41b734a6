"""The web view's controls in headless chromium against a real ``charsim serve`` on loopback.

The delete buttons (the sessions list and the session view), no polling once a session has
ended, errors cleared by the next action that succeeds, and only the buttons of the
session's mode. One server with a token (the pages send it on every API call) and two
session slots; it is killed with its process group at teardown, the browser quit.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import pytest

from charsim.client import Client, ServiceError
from tests.test_service import CHROMEDRIVER, CHROMIUM, Server, serve

pytestmark = [
    pytest.mark.slow,  # a real server, session workers and a browser (~30 s)
    pytest.mark.skipif(CHROMIUM is None or CHROMEDRIVER is None,
                       reason="needs Debian's chromium and chromium-driver (apt-get install "
                       "chromium chromium-driver; make test installs them as root)"),
]

TOKEN = "web-s3cret"
SMALL = {"sim.steps": 60, "demand.density": 900}  # [steps]: a session ends within seconds


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    with serve(tmp_path_factory.mktemp("web"), "--max-sessions", "2", token=TOKEN) as s:
        yield s


@pytest.fixture
def client(server: Server) -> Iterator[Client]:
    """A client whose sessions are deleted at the end of the test (the slots are free again)."""
    c = server.client()
    try:
        yield c
    finally:
        c.close()


@pytest.fixture(scope="module")
def driver() -> Iterator[Any]:
    pytest.importorskip("selenium", reason="needs selenium (the test extras)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
              "--window-size=1280,900"):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    d = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    try:
        yield d
    finally:
        d.quit()


def _until(driver: Any, cond: Any, timeout: float = 20.0) -> Any:
    from selenium.common.exceptions import StaleElementReferenceException
    from selenium.webdriver.support.ui import WebDriverWait

    return WebDriverWait(driver, timeout, ignored_exceptions=(StaleElementReferenceException,)
                         ).until(cond)


def _view(driver: Any, server: Server, sid: str, query: str = "") -> None:
    from selenium.webdriver.common.by import By

    driver.get(f"{server.url}/sessions/{sid}/view?token={TOKEN}{query}")
    _until(driver, lambda d: d.find_element(By.ID, "title").text.startswith(sid))


def _state(driver: Any) -> str:
    from selenium.webdriver.common.by import By

    return driver.find_element(By.ID, "state").text


def _http_errors(driver: Any) -> list[str]:
    """The browser console's failed requests since the last call (get_log empties it)."""
    return [e["message"] for e in driver.get_log("browser")
            if " 409" in e["message"] or " 404" in e["message"]]


def _requests(driver: Any, part: str) -> int:
    return driver.execute_script(
        "return performance.getEntriesByType('resource')"
        ".filter((e) => e.name.includes(arguments[0])).length;", part)


def _quiet_after_the_end(driver: Any, sid: str) -> None:
    """Over 3 s: no failed request in the console, no poll of the vehicles."""
    _http_errors(driver)  # what came before the end
    polls = _requests(driver, f"/v1/sessions/{sid}/vehicles")
    time.sleep(3.0)
    assert _http_errors(driver) == []
    assert _requests(driver, f"/v1/sessions/{sid}/vehicles") == polls


# ---------------------------------------------------------------------- delete
def test_delete_button_in_the_list_frees_the_slot(server: Server, client: Client, driver: Any) -> None:
    from selenium.webdriver.common.by import By

    a, b = (client.create("default", overrides=SMALL, wait=False)["id"] for _ in range(2))
    for sid in (a, b):  # the two start side by side
        assert client.wait(lambda st: st["state"] != "starting", session=sid)["state"] == "ready"
    with pytest.raises(ServiceError) as err:  # both slots in use
        client.create("default", overrides=SMALL)
    assert err.value.status == 503 and "delete one first" in err.value.message

    driver.get(f"{server.url}/?token={TOKEN}")
    row = f'#sessions tbody tr[data-sid="{a}"]'
    button = _until(driver, lambda d: d.find_element(By.CSS_SELECTOR, row + " button.delete"))
    assert button.is_displayed()
    button.click()
    _until(driver, lambda d: d.find_element(By.CSS_SELECTOR, row).get_attribute("data-state")
           == "closed")
    assert "closed" in driver.find_element(By.CSS_SELECTOR, row).text
    assert not driver.find_element(By.CSS_SELECTOR, row + " button.delete").is_displayed()
    other = driver.find_element(By.CSS_SELECTOR, f'#sessions tbody tr[data-sid="{b}"] button.delete')
    assert other.is_displayed()  # the other session keeps its button
    assert driver.find_element(By.ID, "msg").text == ""

    assert client.state(a)["state"] == "closed"
    _until(driver, lambda d: client.health()["sessions"] == 1)  # released once its worker stopped
    c = client.create("default", overrides=SMALL)["id"]  # the slot is free
    assert client.state(c)["state"] == "ready"


def test_delete_button_in_the_view_closes_the_session(server: Server, client: Client,
                                                       driver: Any) -> None:
    from selenium.webdriver.common.by import By

    sid = client.create("default", overrides={**SMALL, "sim.steps": 100_000}, mode="realtime",
                        realtime_factor=5)["id"]
    _view(driver, server, sid, "&autorun=1")
    _until(driver, lambda d: int(d.find_element(By.ID, "stepno").text) > 0)
    assert client.state(sid)["state"] == "running"
    driver.find_element(By.ID, "delete").click()
    _until(driver, lambda d: _state(d) == "closed")
    assert client.state(sid)["state"] == "closed"
    _until(driver, lambda d: client.health()["sessions"] == 0)  # released once its worker stopped
    for id_ in ("run", "pause", "step", "delete"):
        assert not driver.find_element(By.ID, id_).is_enabled()
    _quiet_after_the_end(driver, sid)


# ---------------------------------------------------------------------- the end of a session
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_no_polling_after_the_session_ends(server: Server, client: Client, driver: Any,
                                           mode: str) -> None:
    from selenium.webdriver.common.by import By

    sid = client.create("default", overrides=SMALL, mode=mode, realtime_factor=20)["id"]
    _view(driver, server, sid, "&autorun=1")
    _until(driver, lambda d: d.execute_script("return document.body.dataset.connected") == "1")
    if mode == "lockstep":
        time.sleep(1.0)  # a poll or two of the live session first
        client.step(SMALL["sim.steps"])
    _until(driver, lambda d: _state(d) == "finished")  # the stream's end frame
    assert client.state(sid)["state"] == "finished"
    assert int(driver.find_element(By.ID, "stepno").text) == SMALL["sim.steps"]  # the last picture
    _quiet_after_the_end(driver, sid)

    driver.find_element(By.ID, "delete").click()  # a finished session keeps its slot until deleted
    _until(driver, lambda d: _state(d) == "closed")
    assert client.state(sid)["state"] == "closed"
    _quiet_after_the_end(driver, sid)

    if mode == "realtime":
        return
    _view(driver, server, sid)  # opened after the end: the final state, nothing polled
    _until(driver, lambda d: _state(d) == "closed")
    assert driver.find_element(By.ID, "msg").text == ""
    _quiet_after_the_end(driver, sid)


# ---------------------------------------------------------------------- controls by mode
def test_only_the_controls_of_the_sessions_mode(server: Server, client: Client, driver: Any) -> None:
    from selenium.webdriver.common.by import By

    shown = {"realtime": {"run", "pause"}, "lockstep": {"step"}}
    sids = {m: client.create("default", overrides={**SMALL, "sim.steps": 100_000}, mode=m)["id"]
            for m in ("realtime", "lockstep")}
    for mode, sid in sids.items():
        _view(driver, server, sid)
        _until(driver, lambda d, want=shown[mode]: all(d.find_element(By.ID, i).is_displayed()
                                                       for i in want))
        visible = {i for i in ("run", "pause", "step", "delete")
                   if driver.find_element(By.ID, i).is_displayed()}
        assert visible == shown[mode] | {"delete"}, mode

    # a stale error goes with the next action that succeeds (the lockstep view is open)
    driver.execute_script("document.getElementById('run').click();")  # hidden: answered 409
    _until(driver, lambda d: "realtime sessions" in d.find_element(By.ID, "msg").text)
    driver.find_element(By.ID, "step").click()
    _until(driver, lambda d: d.find_element(By.ID, "msg").text == "")
    _until(driver, lambda d: int(d.find_element(By.ID, "stepno").text) >= 10)
    assert client.state(sids["lockstep"])["step"] == 10



# ---------------------------------------------------------------------- warnings
def test_the_view_shows_the_sessions_warnings(server: Server, client: Client, driver: Any) -> None:
    """A session whose observer is noisier than the shipped IIN was trained for says so over
    HTTP and in its view; a session as shipped shows no warning."""
    from selenium.webdriver.common.by import By

    noisy = client.create("default", overrides={**SMALL, "observer.noise": 0.1})
    plain = client.create("default", overrides=SMALL)
    assert plain["warnings"] == []
    assert len(noisy["warnings"]) == 1
    assert noisy["warnings"][0].startswith(
        "observer noise 0.1, but the IIN was trained at noise 0:")
    assert client.state(noisy["id"])["warnings"] == noisy["warnings"]

    _view(driver, server, noisy["id"])
    _until(driver, lambda d: d.find_element(By.ID, "warnings").is_displayed())
    items = [li.text for li in driver.find_elements(By.CSS_SELECTOR, "#warnings li")]
    assert items == ["warning: " + noisy["warnings"][0]]
    _view(driver, server, plain["id"])
    assert not driver.find_element(By.ID, "warnings").is_displayed()
    assert driver.find_elements(By.CSS_SELECTOR, "#warnings li") == []


# ---------------------------------------------------------------------- attach from the form
def test_the_start_form_attaches_to_a_running_sumo(server: Server, client: Client, driver: Any,
                                                    tmp_path: Any) -> None:
    """"attach to a running SUMO" swaps steps and seed for host, port and order; the session
    it starts joins that SUMO (realtime, factor 0: as fast as its owner steps), and its view
    shows the owner's vehicles. The owner finishes its steps after the delete."""
    import json

    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select

    from tests.test_attach import driver as owner
    from tests.test_attach import own_sumo, stop
    from tests.test_cosim import free_port

    port = free_port()
    log = tmp_path / "owner.json"
    sumo = own_sumo(tmp_path, port, 0.1)
    drv = owner(port, 3000, log)
    try:
        driver.get(f"{server.url}/?token={TOKEN}")
        assert driver.find_element(By.ID, "steps").is_displayed()
        assert not driver.find_element(By.ID, "port").is_displayed()
        Select(driver.find_element(By.ID, "scenario")).select_by_value("attach")
        assert not driver.find_element(By.ID, "steps").is_displayed()
        driver.find_element(By.ID, "port").send_keys(str(port))
        factor = driver.find_element(By.ID, "factor")
        factor.clear()
        factor.send_keys("0")
        driver.find_element(By.CSS_SELECTOR, "#start button[type=submit]").click()
        _until(driver, lambda d: "/view" in d.current_url, timeout=60)
        sid = driver.current_url.split("/sessions/")[1].split("/")[0]
        # the table is rebuilt at an animation frame after the count (#nveh) is set: its kinds
        # read in one script, until the rebuilt table has rows
        kinds: list[str] = []

        def rows(d: Any) -> bool:
            kinds[:] = d.execute_script(
                "return [...document.querySelectorAll('#vehicles tbody tr')]"
                ".map((tr) => tr.cells[1].textContent);")
            return bool(kinds)

        _until(driver, rows, timeout=60)
        assert set(kinds) == {"external"}, kinds
        s = client.state(sid)
        assert s["attach"] == {"host": "localhost", "port": port, "order": 2}
        assert s["mode"] == "realtime" and s["state"] == "running"
        assert client.delete(sid)["state"] == "closed"
        assert drv.wait(timeout=300) == 0, drv.communicate()[1].decode()
        assert json.loads(log.read_text())["steps"] == 3000
        assert sumo.wait(timeout=30) == 0
    finally:
        stop(drv, sumo)
