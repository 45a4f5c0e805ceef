"""`aegis ui`: the MLflow UI on the runs' store, with direct links to each sweep's runs table.

MLflow 3's UI opens an experiment in its GenAI view ("Send your first trace"); the runs table is
at #/experiments/<id>/runs. The links printed here go there, filtered to the job runs and sorted
by name, which also shows a sweep's child runs flat instead of folded under the parent run.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

START_TIMEOUT = 120.0
"""Seconds to wait for the server to answer (mlflow 3.18 takes about 20-30 s here)."""
STOP_TIMEOUT = 10.0
KINDS = ("job", "trial")
"""Run kinds (tag aegis.kind) whose runs table is worth a link; parents fold them otherwise."""


class ServerError(Exception):
    """The MLflow server did not start or stopped on its own (exit 1: not the user's input)."""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "ui", help="MLflow UI on the runs' store, with links to each sweep's runs table",
        description="Start the MLflow UI (mlflow server, from this Python) against the store "
                    "$MLFLOW_TRACKING_URI (else ./mlflow.db), print a link to the runs table of "
                    "every experiment and sweep with aegis runs, and serve until Ctrl-C. If the "
                    "tracking URI is an http(s) server, only print the links to it.")
    parser.add_argument("--port", type=int, default=5000, help="port to serve on (default: 5000)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="interface to bind (default: 127.0.0.1, this machine only)")
    parser.add_argument("--no-browser", action="store_true",
                        help="do not open the first link in a web browser")
    parser.add_argument("--timeout", type=float, default=START_TIMEOUT, metavar="SECONDS",
                        help=f"how long to wait for the server to start (default: {START_TIMEOUT:g})")
    parser.set_defaults(func=_ui)


# ---- links (pure) -------------------------------------------------------------------------------

def runs_url(base: str, experiment_id: str, search_filter: str) -> str:
    """The runs table of an experiment, filtered and sorted by run name.

    Sorting by anything but the start time stops the UI from folding child runs under their
    parent, so a sweep's jobs are rows of their own."""
    query = urllib.parse.urlencode(
        {"searchFilter": search_filter, "orderByKey": "tags.`mlflow.runName`", "orderByAsc": "true"},
        quote_via=urllib.parse.quote)
    return f"{base.rstrip('/')}/#/experiments/{experiment_id}/runs?{query}"


def kind_filter(kind: str, sweep: str = "") -> str:
    text = f"tags.`aegis.kind` = '{kind}'"
    if sweep:
        text += f" and tags.`aegis.sweep` = '{sweep}'"
    return text


def collect_links(client, base: str) -> list[tuple[str, str]]:
    """(label, url) for each experiment's aegis job/trial runs and for each sweep in it."""
    from aegis.tracking.runs import search as search_all_runs

    links = []
    for exp in client.search_experiments():
        for kind in KINDS:
            if not client.search_runs([exp.experiment_id], kind_filter(kind), max_results=1):
                continue
            label = f"experiment {exp.name}: {'jobs' if kind == 'job' else 'trials'}"
            links.append((label, runs_url(base, exp.experiment_id, kind_filter(kind))))
            if kind == "job":
                parents = search_all_runs(client, [exp.experiment_id], kind_filter("sweep"))
                for sweep in sorted({p.data.tags.get("aegis.sweep", "") for p in parents} - {""}):
                    if "'" not in sweep:
                        links.append((f"  sweep {sweep}", runs_url(
                            base, exp.experiment_id, kind_filter("job", sweep))))
    return links


def server_command(backend_uri: str, host: str, port: int) -> list[str]:
    # One worker: the UI is for one person, and the machine's cores are for training.
    return [sys.executable, "-m", "mlflow", "server", "--backend-store-uri", backend_uri,
            "--host", host, "--port", str(port), "--workers", "1"]


# ---- the command --------------------------------------------------------------------------------

def _ui(args: argparse.Namespace) -> int:
    from aegis.errors import ConfigError
    from aegis.tracking.store import check_store, read_store as open_client
    from aegis.tracking.store import tracking_uri

    if not 0 < args.port < 65536:
        raise ConfigError(f"--port must be in 1..65535, got {args.port}")
    uri = tracking_uri()
    if uri.startswith(("http://", "https://")):
        return _links_only(uri)
    if not uri.startswith(("sqlite:", "postgresql:", "postgresql+", "mysql")):
        raise ConfigError(f"aegis ui serves a database store (sqlite, postgresql, mysql) or links "
                          f"to an http server; MLFLOW_TRACKING_URI is '{uri}'")
    _check_port_free(args.host, args.port)
    check_store(uri)  # before the server, which would create a missing SQLite file

    base = f"http://{_url_host(args.host)}:{args.port}"
    fd, log_name = tempfile.mkstemp(prefix="aegis-ui-", suffix=".log")
    os.close(fd)
    log = Path(log_name)
    print(f"starting the MLflow UI on {base} (store: {uri}; server log: {log})", flush=True)
    with open(log, "wb") as log_file:
        # Its own session, so that Ctrl-C reaches this process only and the shutdown below
        # stops the server and the workers it forks, as one process group.
        child = subprocess.Popen(server_command(uri, args.host, args.port), stdout=log_file,
                                 stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                 start_new_session=True)
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    # Ctrl-C stops the UI even when started where SIGINT is ignored (a background job of a
    # non-interactive shell inherits SIG_IGN, and Python then never raises KeyboardInterrupt).
    previous_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    keep_log = False  # only a server that failed leaves its log behind
    try:
        # Read the links while the server boots (it takes 20 s or more); a store that cannot be
        # read is a one-line error, and the server is stopped on the way out.
        client, uri = open_client(uri)
        links = collect_links(client, base)
        _wait_until_up(child, base, args.timeout, log)
        _print_links(base, links)
        if links and not args.no_browser and _has_display():
            import webbrowser

            webbrowser.open(links[0][1])
        print("serving; Ctrl-C stops it", flush=True)
        code = child.wait()
        keep_log = True
        print(f"aegis ui: error: the MLflow server exited with code {code}; its log: {log}",
              file=sys.stderr)
        return 1
    except ServerError as err:
        keep_log = True
        print(f"aegis ui: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("stopping the MLflow UI", flush=True)
        return 0
    finally:
        _stop(child)
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGINT, previous_int)
        if not keep_log:
            log.unlink(missing_ok=True)


def _links_only(uri: str) -> int:
    from aegis.tracking.store import read_store as open_client

    client, uri = open_client(uri)
    _print_links(uri, collect_links(client, uri))
    return 0


def _print_links(base: str, links: list[tuple[str, str]]) -> None:
    print(f"MLflow UI: {base}", flush=True)
    if not links:
        print("no aegis runs in this store yet", flush=True)
        return
    print("runs tables (Columns > Parameters adds alpha, penalty, seed):", flush=True)
    for label, url in links:
        print(f"  {label}: {url}", flush=True)


def _wait_until_up(child: subprocess.Popen, base: str, timeout: float, log: Path) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if child.poll() is not None:
            raise ServerError(f"the MLflow server exited with code {child.returncode} before "
                             f"answering: {_last_line(log)} (log: {log})")
        try:
            with urllib.request.urlopen(f"{base}/health", timeout=2) as response:
                if response.status == 200:
                    return
        except (urllib.error.URLError, OSError):
            pass
        time.sleep(0.5)
    raise ServerError(f"the MLflow server did not answer {base}/health within {timeout:g} s "
                     f"(log: {log})")


def _stop(child: subprocess.Popen, term_wait: float = STOP_TIMEOUT) -> None:
    """SIGTERM to the server's process group, then SIGKILL if it lingers."""
    for sig, wait in ((signal.SIGTERM, term_wait), (signal.SIGKILL, 5.0)):
        if child.poll() is not None:
            break
        try:
            os.killpg(child.pid, sig)
        except ProcessLookupError:
            return
        try:
            child.wait(wait)
            break
        except subprocess.TimeoutExpired:
            continue
    # Workers that outlived the server's main process (uvicorn's, the job runner) go too.
    try:
        os.killpg(child.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def _check_port_free(host: str, port: int) -> None:
    from aegis.errors import ConfigError

    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        try:
            s.bind((host, port))
        except OSError as err:
            raise ConfigError(f"cannot serve on {host}:{port} ({err.strerror}); "
                              "pass another --port") from None


def _url_host(host: str) -> str:
    if host in ("0.0.0.0", "::", ""):
        return "127.0.0.1"
    return f"[{host}]" if ":" in host else host


def _has_display() -> bool:
    # Without one, webbrowser falls back to text browsers that would take over the terminal.
    return sys.platform in ("darwin", "win32") or bool(
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _last_line(log: Path) -> str:
    try:
        lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return "no log"
    return lines[-1].strip() if lines else "empty log"


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt
