"""`aegis ui`: its links, its errors, and a real headless Chromium on the runs table it serves."""

from __future__ import annotations

import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
from pathlib import Path

import pytest

from aegis.cli import main
from aegis.cli.ui import kind_filter, runs_url, server_command

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
# Flags for a closed network: nothing may try to phone home or update itself.
CHROMIUM_FLAGS = ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic",
                  "--no-first-run", "--disable-background-networking", "--disable-component-update",
                  "--disable-sync", "--disable-dev-shm-usage", "--window-size=1600,900")


def test_runs_url_opens_the_runs_table_filtered_and_sorted_by_name():
    url = runs_url("http://127.0.0.1:5000/", "7", kind_filter("job", "smoke"))
    head, fragment = url.split("#", 1)
    assert head == "http://127.0.0.1:5000/"
    path, query = fragment.split("?", 1)
    assert path == "/experiments/7/runs"
    assert urllib.parse.parse_qs(query) == {
        "searchFilter": ["tags.`aegis.kind` = 'job' and tags.`aegis.sweep` = 'smoke'"],
        "orderByKey": ["tags.`mlflow.runName`"], "orderByAsc": ["true"]}
    assert "+" not in query  # the UI reads %20 as a space; '+' would stay a '+'


def test_server_command_is_this_pythons_mlflow_on_the_tracking_store():
    cmd = server_command("sqlite:////x/mlflow.db", "127.0.0.1", 5001)
    assert cmd[:4] == [sys.executable, "-m", "mlflow", "server"]
    assert cmd[cmd.index("--backend-store-uri") + 1] == "sqlite:////x/mlflow.db"
    assert cmd[cmd.index("--host") + 1] == "127.0.0.1" and cmd[cmd.index("--port") + 1] == "5001"


def test_ui_errors_are_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'none.db'}")
    assert main(["ui", "--no-browser"]) == 2
    assert capsys.readouterr().err == (f"aegis ui: error: no MLflow store at {tmp_path / 'none.db'} "
                                       "(set MLFLOW_TRACKING_URI or run where the sweep ran)\n")
    port = _free_port()
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"http://127.0.0.1:{port}")
    assert main(["ui"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"aegis ui: error: cannot reach the MLflow server http://127.0.0.1:{port}: ")
    assert err.count("\n") == 1
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "file:///somewhere/mlruns")
    assert main(["ui"]) == 2
    assert "MLFLOW_TRACKING_URI is 'file:///somewhere/mlruns'" in capsys.readouterr().err


def test_ui_refuses_a_port_in_use(tmp_path, monkeypatch, capsys):
    db = tmp_path / "mlflow.db"
    db.write_bytes(b"")  # only its existence is checked before the port
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{db}")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        assert main(["ui", "--port", str(port), "--no-browser"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"aegis ui: error: cannot serve on 127.0.0.1:{port} (")
    assert err.endswith("pass another --port\n")


def test_a_server_that_dies_while_starting_is_named_with_its_last_log_line(tmp_path):
    from aegis.cli.ui import ServerError, _wait_until_up

    log = tmp_path / "server.log"
    with open(log, "wb") as f:
        child = subprocess.Popen([sys.executable, "-c", "print('Address in use'); raise SystemExit(3)"],
                                 stdout=f)
    with pytest.raises(ServerError, match=r"^the MLflow server exited with code 3 before answering: "
                                          r"Address in use \(log: "):
        _wait_until_up(child, f"http://127.0.0.1:{_free_port()}", 30, log)


def test_stop_ends_the_whole_process_group():
    from aegis.cli.ui import _stop

    # A parent that ignores SIGTERM and a grandchild: both must be gone afterwards.
    script = ("import signal, subprocess, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
              "p = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)']); "
              "print(p.pid, flush=True); time.sleep(60)")
    child = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                             start_new_session=True)
    grandchild = int(child.stdout.readline())
    started = time.monotonic()
    _stop(child, term_wait=1.0)
    assert child.poll() is not None and time.monotonic() - started < 10
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and _alive(grandchild):
        time.sleep(0.1)
    assert not _alive(grandchild)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie is dead; its parent (here: init) reaps it
        return f.read().split(") ")[1][0] != "Z"


# ---- a real browser on a real server ------------------------------------------------------------

def make_smoke_runs(uri: str) -> tuple[str, list[dict[str, str]]]:
    """Runs shaped like the smoke sweep's: a parent run and job runs with the conventions' tags,
    params and eval metrics. Returns the experiment id and each job's name, alpha, penalty, seed.

    (To be swapped for a real smoke sweep once the launcher lands.)"""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    eid = client.create_experiment("smoke")
    tags = {"aegis.sweep": "smoke", "aegis.git_commit": "0" * 40, "aegis.host": "test"}
    parent = client.create_run(eid, run_name="smoke", tags={**tags, "aegis.kind": "sweep"})
    jobs = []
    for alpha, penalty, seed in [(0.9, 8.0, 0), (0.9, 8.0, 1), (0.5, 4.0, 0)]:
        name = f"HalfCheetahVel-a{alpha:g}-n{penalty:g}-s{seed}"
        run = client.create_run(eid, run_name=name, tags={
            **tags, "mlflow.parentRunId": parent.info.run_id, "aegis.kind": "job",
            "aegis.job_key": name, "aegis.config_digest": f"{alpha}{penalty}{seed}",
            "aegis.task": "HalfCheetahVel", "aegis.method": "aegis"})
        params = {"task": "OfflineHalfCheetahVelocityGymnasium-v1", "method": "aegis",
                  "alpha": str(alpha), "penalty": str(penalty), "seed": str(seed)}
        for key, value in params.items():
            client.log_param(run.info.run_id, key, value)
        client.log_metric(run.info.run_id, "eval/fr/2.0", 1.0 - 0.1 * seed, step=100)
        client.log_metric(run.info.run_id, "eval/crr/2.0", 0.5, step=100)
        client.set_terminated(run.info.run_id)
        jobs.append({"name": name, **params})
    client.set_terminated(parent.info.run_id)
    return eid, jobs


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _require_browser():
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if not os.path.exists(p)]
    try:
        import selenium  # noqa: F401
    except ImportError:
        missing.append("selenium")
    if missing:
        message = f"needs {', '.join(missing)} (make system-deps; pip install .[test])"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)


def _process_state(pid: int) -> str:
    """State, blocked and ignored signal masks, and kernel wait channel of a process."""
    try:
        status = Path(f"/proc/{pid}/status").read_text().splitlines()
        wchan = Path(f"/proc/{pid}/wchan").read_text()
    except OSError as err:
        return f"unreadable: {err}"
    keep = [ln for ln in status if ln.startswith(("State:", "SigBlk:", "SigIgn:", "SigCgt:", "Threads:"))]
    return "; ".join(keep + [f"wchan: {wchan}"])


def _kill_servers_of(store: Path) -> None:
    """SIGKILL every process whose command line names `store` (a leaked MLflow server)."""
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                if str(store).encode() in (proc / "cmdline").read_bytes():
                    os.kill(int(proc.name), signal.SIGKILL)
            except (OSError, ProcessLookupError):
                pass


class UiProcess:
    """`aegis ui` as a subprocess; its stdout lines arrive on a queue."""

    def __init__(self, uri: str, port: int):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "aegis", "ui", "--port", str(port), "--no-browser",
             "--timeout", "170"],
            cwd=ROOT, env={**os.environ, "MLFLOW_TRACKING_URI": uri},
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
        self.lines: queue.Queue[str] = queue.Queue()
        self.output: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def wait_for(self, prefix: str, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.5)
            except queue.Empty:
                if self.proc.poll() is not None:
                    break
                continue
            self.output.append(line)
            if line.strip().startswith(prefix):
                return line
        raise AssertionError(f"no line starting {prefix!r} within {timeout} s; output so far:\n"
                             + "\n".join(self.output))

    def drain(self) -> None:
        """Collect what is left of the output once the process has exited."""
        while True:
            try:
                self.output.append(self.lines.get(timeout=2))
            except queue.Empty:
                return

    def stop(self, store: Path | None = None) -> int:
        """Ctrl-C, as a user would. If `aegis ui` does not exit, its group and any server still
        serving `store` are killed, and the error says what the process was doing."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                return self.proc.wait(60)  # the server has 10 s to stop, then SIGKILL; a busy machine is slow
            except subprocess.TimeoutExpired:
                state = _process_state(self.proc.pid)
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)
                if store is not None:
                    _kill_servers_of(store)
                self.drain()
                raise AssertionError(f"aegis ui ignored SIGINT for 60 s ({state}); output:\n"
                                     + "\n".join(self.output)) from None
        return self.proc.returncode


def _browser(profile: str):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in CHROMIUM_FLAGS + (f"--user-data-dir={profile}",):
        options.add_argument(flag)
    # An explicit driver path: Selenium Manager never looks for (or downloads) one.
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)


def _toggle_columns(driver, wait, names):
    """Toggle columns in the Columns menu (the UI shows no param column by default)."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support import expected_conditions as ec

    # The assistant panel takes a third of the width on a first visit; close it if it is there.
    for button in driver.find_elements(By.CSS_SELECTOR, "button[aria-label='Close']"):
        if button.is_displayed():
            button.click()
    wait.until(ec.element_to_be_clickable((By.XPATH, "//button[normalize-space()='Columns']"))).click()
    for name in names:
        box = wait.until(ec.element_to_be_clickable((
            By.XPATH, f"//div[contains(@class,'tree-treenode')][.//span[@title='{name}']]"
                      "//span[contains(@class,'tree-checkbox')]")))
        box.click()
    driver.find_element(By.TAG_NAME, "body").send_keys(Keys.ESCAPE)


def _rows_by_run(driver) -> dict[str, list[str]]:
    """Cell texts per run id: the grid draws the pinned name column and the rest as separate
    rows that share a row-id."""
    from selenium.webdriver.common.by import By

    rows: dict[str, list[str]] = {}
    for row in driver.find_elements(By.CSS_SELECTOR, "[role=row][row-id]"):
        texts = [c.text for c in row.find_elements(By.CSS_SELECTOR, "[role=gridcell]")]
        lines = [ln.strip() for t in texts for ln in t.splitlines() if ln.strip()]
        rows.setdefault(row.get_attribute("row-id"), []).extend(lines)
    return rows


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_chromium_shows_the_runs_table_with_names_alpha_penalty_seed(tmp_path):
    _require_browser()
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.ui import WebDriverWait

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    experiment_id, jobs = make_smoke_runs(uri)
    port = _free_port()
    ui = UiProcess(uri, port)
    driver = None
    try:
        # mlflow 3.18 answers after 20-30 s here, 50 s when the machine is busy: be generous.
        ui.wait_for("serving", timeout=180)
        link = next(ln for ln in ui.output if ln.strip().startswith("experiment smoke: jobs:"))
        url = link.split(": ", 2)[2]
        assert url.startswith(f"http://127.0.0.1:{port}/#/experiments/{experiment_id}/runs?")
        assert any(ln.strip().startswith("sweep smoke: http") for ln in ui.output)

        driver = _browser(tempfile.mkdtemp(dir=tmp_path, prefix="chromium-"))
        wait = WebDriverWait(driver, 60)
        driver.get(url)
        for job in jobs:  # each job is a row of its own, not folded under the parent
            wait.until(ec.presence_of_element_located((By.LINK_TEXT, job["name"])))
        # Untick three default attribute columns so that the params fit on the screenshot.
        _toggle_columns(driver, wait, ("Dataset", "Source", "Models", "alpha", "penalty", "seed"))
        wait.until(ec.presence_of_element_located(
            (By.XPATH, "//*[@role='columnheader'][normalize-space()='seed']")))
        time.sleep(1)  # let the grid finish laying out the new columns before the screenshot
        shot = tmp_path / "mlflow-runs-table.png"
        assert driver.save_screenshot(str(shot))

        # Exactly the job runs, each a row of its own (no parent row folding them away).
        names = [a.text for a in driver.find_elements(By.CSS_SELECTOR, "[role=gridcell] a") if a.text]
        assert sorted(names) == sorted(job["name"] for job in jobs)
        rows = [cells for cells in _rows_by_run(driver).values() if cells]
        for job in jobs:
            [cells] = [c for c in rows if job["name"] in c]
            # The last three columns are the params ticked, as MLflow shows them (0.9, 8.0, 0).
            assert cells[-3:] == [job["alpha"], job["penalty"], job["seed"]], cells

        data = shot.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
        if os.environ.get("AEGIS_UI_SCREENSHOT"):  # a place to keep it for a person to look at
            shutil.copy(shot, os.environ["AEGIS_UI_SCREENSHOT"])
    finally:
        if driver is not None:
            driver.quit()
        failing = sys.exc_info()[0] is not None
        try:
            code = ui.stop(tmp_path / "mlflow.db")
        except AssertionError as err:
            if not failing:
                raise
            print(err, file=sys.stderr)  # the test's own failure is the news; this is secondary
            code = -1
    ui.drain()
    assert code == 0, "\n".join(ui.output)
    assert ui.output[-1] == "stopping the MLflow UI"
    with socket.socket() as s:  # the server went with it
        assert s.connect_ex(("127.0.0.1", port)) != 0
