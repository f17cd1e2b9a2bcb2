"""`make ui` in a real browser: headless Debian Chromium driven by Selenium (Debian's chromedriver).

One module-scoped store, built with the project's own stages: a tiny planner, and two pipeline
executions (parent runs named like DVC experiments, ``vla.seed`` 1 and 2) each running the
``register`` and ``promote`` stages in-process, so the parent runs carry the headline metrics and
params, ``lapla-planner`` has v1 and v2, and v2 (the better success rate) is ``@champion``. The
server is `make ui`'s own command, scripts/ui.py, on a free port; the browser opens the URL it
prints, the compare view of the two parent runs, and the registry pages. Each view is saved as a
screenshot under the test's tmp dir and, with ``LAPLA_UI_SCREENSHOTS=<dir>``, into that dir
(docs/ui/ holds one of each). Run it alone: ``.venv/bin/python -m pytest tests/test_ui_browser.py``."""

from __future__ import annotations

import json
import os
import runpy
import shutil
import signal
import socket
import sys
import warnings
from pathlib import Path

import pytest
import yaml
from conftest import REPO, FrameFactory, git_commit_all, repo_params
from mlflow_store import fresh_store
from test_registry import write_evals
from test_vla_common import tiny_planner

sys.path.insert(0, str(REPO / "scripts"))
import ui  # noqa: E402

from lapla.vla.planner import artifact_digest  # noqa: E402

pytestmark = pytest.mark.slow  # a real MLflow server and browser

CHROMIUM, CHROMEDRIVER = Path("/usr/bin/chromium"), Path("/usr/bin/chromedriver")
# seconds: the machine is slow (under the full suite's two workers it is busy), the UI loads its
# bundle and then queries the server
WAIT = 120
EXPERIMENTS = {
    "exp-seed1": {"seed": 1, "sr": 60.0, "fault": 5.0, "l2": 1.5},
    "exp-seed2": {"seed": 2, "sr": 70.0, "fault": 4.0, "l2": 1.4},
}


def run_stage(root: Path, stage: str) -> None:
    """pipeline/<stage>.py's main() in this process, in ``root``; fails the test on a non-zero exit."""
    code = runpy.run_path(str(REPO / "pipeline" / f"{stage}.py"), run_name=f"lapla_stage_{stage}")["main"]()
    assert code == 0, f"the {stage} stage exited with {code}"


def build_store(root: Path) -> dict:
    """The real store in ``root``: ``{"store", "parents": {name: {"run_id", "commit"}}}``."""
    import mlflow

    planner = tiny_planner(root / "tiny", FrameFactory())
    shutil.copytree(planner, root / "models" / "planner")
    digest = artifact_digest(root / "models" / "planner")
    fresh_store(root)
    (root / ".gitignore").write_text("mlflow.db\nmlartifacts/\n/models\n/tiny\n")
    parents = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(root)
        for var in ("MLFLOW_TRACKING_URI", "DVC_ROOT", "DVC_STAGE", "DVC_EXP_BASELINE_REV"):
            mp.setenv(var, "unset")  # set then deleted: the context restores the caller's value
            mp.delenv(var)
        for name, exp in EXPERIMENTS.items():
            params = repo_params()
            params["vla"]["seed"] = exp["seed"]  # as `dvc exp run -S vla.seed=N` writes it
            (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
            write_evals(root, digest, l2_3s=exp["l2"], sr=exp["sr"], fault=exp["fault"])
            commit = git_commit_all(root, name)
            mp.setenv("DVC_EXP_NAME", name)
            mp.setenv("LAPLA_PIPELINE_KEY", f"ui-test:{name}")
            run_stage(root, "register")
            run_stage(root, "promote")
            record = json.loads((root / "reports" / "register" / "mlflow_run.json").read_text())
            parents[name] = {"run_id": record["parent_run_id"], "commit": commit}
        mlflow.tracking._tracking_service.utils._tracking_uri = None
    return {"store": root / "mlflow.db", "parents": parents}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return build_store(tmp_path_factory.mktemp("ui-store"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(store):
    """`make ui`'s own command (scripts/ui.py) on the store, on a free port: its printed URL, its
    process and the processes it started. Its output is drained by a thread (the server logs every
    request there) that signals when the URL line arrives or the output ends."""
    import subprocess
    import threading

    import psutil

    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, str(REPO / "scripts" / "ui.py"), "--store", str(store["store"]), "--port", str(port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines, printed, url_line = [], {}, threading.Event()

    def drain():
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("MLflow UI"):
                printed["url"] = line.rsplit(": ", 1)[1].strip()
                url_line.set()
        url_line.set()  # its output ended: it exited

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    url_line.wait(120)
    if "url" not in printed:
        proc.send_signal(signal.SIGINT)  # stops the server too if one runs
        proc.wait(60)
        pytest.fail(f"scripts/ui.py printed no URL within 120 s (exit code {proc.poll()}):\n" + "".join(lines[-40:]))
    children = psutil.Process(proc.pid).children(recursive=True)
    yield {
        "proc": proc,
        "url": printed["url"],
        "base": f"http://127.0.0.1:{port}",
        "children": children,
        "output": lines,
        "reader": reader,
    }
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        proc.wait(60)


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    missing = [str(p) for p in (CHROMIUM, CHROMEDRIVER) if not p.is_file()]
    if missing:
        pytest.fail(
            f"{' and '.join(missing)} missing: the browser test needs Debian's chromium and chromium-driver "
            "(`make test` installs them: TEST_DEBIAN_PACKAGES in the Makefile; or apt-get install -y chromium "
            "chromium-driver)"
        )
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu", "--window-size=1280,800"):
        options.add_argument(arg)
    log = tmp_path_factory.mktemp("chromedriver") / "chromedriver.log"
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER), log_output=str(log)), options=options)
    driver.execute_cdp_cmd(
        "Emulation.setDeviceMetricsOverride",  # the page itself 1280x800 (the screenshots)
        {"width": 1280, "height": 800, "deviceScaleFactor": 1, "mobile": False},
    )
    driver.set_page_load_timeout(WAIT)
    yield driver
    driver.quit()


@pytest.fixture(scope="module")
def ui_page(browser, server):
    """The browser on the server's origin, with MLflow's assistant panel marked as auto-opened once
    (it opens on a local server's first load and would cover a quarter of each screenshot)."""
    browser.get(server["base"] + "/health")
    browser.execute_script("localStorage.setItem('mlflow.assistant.fab.autoOpenedOnFirstLoad_v1', 'true')")
    return browser


def wait_for(driver, css: str, *texts: str, attribute: str | None = None) -> str:
    """Wait up to WAIT s for an element matching ``css`` whose text contains each of ``texts``;
    returns its text (or its ``attribute``), read in the same poll: the UI re-renders, so an element
    found once may be replaced by the next poll."""
    from selenium.common.exceptions import StaleElementReferenceException
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    def found(d):
        for element in d.find_elements(By.CSS_SELECTOR, css):
            text = element.text
            if all(t in text for t in texts):
                return element.get_attribute(attribute) if attribute else text or " "
        return False

    return WebDriverWait(driver, WAIT, poll_frequency=0.25, ignored_exceptions=(StaleElementReferenceException,)).until(
        found, f"no {css!r} with {texts} on {driver.current_url} within {WAIT} s"
    )


def click(driver, css: str) -> None:
    """Click the first element matching ``css`` once it is visible and enabled (up to WAIT s)."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.ui import WebDriverWait

    WebDriverWait(driver, WAIT).until(
        ec.element_to_be_clickable((By.CSS_SELECTOR, css)),
        f"no clickable {css!r} on {driver.current_url} within {WAIT} s",
    ).click()


def screenshot(driver, tmp_path: Path, name: str) -> None:
    """``<name>.png`` (the 1280x800 page, in 64 colours: a fifth of the size) under the test's tmp
    dir and, when set, under LAPLA_UI_SCREENSHOTS."""
    import io

    from PIL import Image

    path = tmp_path / f"{name}.png"
    image = Image.open(io.BytesIO(driver.get_screenshot_as_png())).convert("RGB")
    image.quantize(colors=64, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)
    if os.environ.get("LAPLA_UI_SCREENSHOTS"):
        out = Path(os.environ["LAPLA_UI_SCREENSHOTS"])
        out.mkdir(parents=True, exist_ok=True)
        shutil.copy(path, out / path.name)


def header(name: str) -> str:
    return f'[data-testid="sort-header-{name}"]'


def sweep_until(driver, what: str, seen) -> None:
    """Wait up to WAIT s for ``seen(driver)`` to be true somewhere along the runs table. AG Grid
    renders only the columns in sight, and where a column lies depends on the other columns'
    widths (the machine's fonts): sweep the table from its left end to its right end, 400 px at a
    time, until it is; the table is left at its left end."""
    import time

    deadline = time.monotonic() + WAIT
    sweep = """const v = document.querySelector('.ag-body-horizontal-scroll-viewport');
               if (!v) return -1; v.scrollLeft = arguments[0]; return v.scrollWidth - v.clientWidth;"""
    try:
        while True:
            offset, end = 0, 0
            while offset <= end:
                end = driver.execute_script(sweep, offset)
                time.sleep(0.25)  # the grid renders the columns now in sight
                if seen(driver):
                    return
                offset += 400
            if time.monotonic() > deadline:
                raise AssertionError(f"no {what} on {driver.current_url} within {WAIT} s")
    finally:
        driver.execute_script(sweep, 0)


def wait_for_header(driver, name: str) -> None:
    from selenium.webdriver.common.by import By

    sweep_until(driver, f"column header {name!r}", lambda d: d.find_elements(By.CSS_SELECTOR, header(name)))


def wait_for_cells(driver, row_index: str, *texts: str) -> None:
    """Each of ``texts`` in a cell of the runs table's row ``row_index`` (not necessarily in sight together)."""
    from selenium.common.exceptions import StaleElementReferenceException
    from selenium.webdriver.common.by import By

    missing = set(texts)

    def seen(d):
        try:
            for row in d.find_elements(By.CSS_SELECTOR, f'.ag-center-cols-container .ag-row[row-index="{row_index}"]'):
                missing.difference_update({t for t in missing if t in row.text})
        except StaleElementReferenceException:
            pass  # re-rendered: the next poll reads it again
        return not missing

    sweep_until(driver, f"cells {texts} in row {row_index}", seen)


# ------------------------------------------------------------------ the views


def test_printed_url_opens_the_runs_table_with_the_headline_columns(ui_page, server, store, tmp_path):
    from selenium.webdriver.common.by import By

    assert server["url"] == ui.runs_url(server["base"], "1")
    headline = ["Version", *ui.HEADLINE_METRICS, *ui.HEADLINE_PARAMS]
    for attempt in (1, 2):
        ui_page.get(server["url"])
        wait_for(ui_page, '[data-testid="saved-views-trigger"]', ui.VIEW_NAME)  # the saved view is the one shown
        for name in EXPERIMENTS:  # the runs have loaded (the view's columns render with them)
            wait_for(ui_page, ".ag-pinned-left-cols-container .ag-row", name)
        try:
            for name in headline:  # the headline columns
                wait_for_header(ui_page, name)
            break
        except AssertionError as missing:
            # Seen in CI and in one of three full-suite runs here, under load: the view's name shows and the runs load,
            # but the "Version" column never does. Keep what the page showed, load it once more,
            # and say so; a second miss fails.
            shown = [
                e.get_attribute("data-testid")
                for e in ui_page.find_elements(By.CSS_SELECTOR, '[data-testid^="sort-header-"]')
            ]
            screenshot(ui_page, tmp_path, f"runs_missing_columns_{attempt}")
            if attempt == 2:
                raise AssertionError(
                    f"the runs table shows {shown}, not all of {headline}, after a reload too"
                ) from missing
            warnings.warn(
                f"the runs table's first load showed the headers {shown}, not all of {headline}; "
                f"a reload showed them (screenshot in {tmp_path})",
                stacklevel=2,
            )
    for name, exp in EXPERIMENTS.items():  # each pipeline execution is a row: its commit and its numbers
        index = wait_for(ui_page, ".ag-pinned-left-cols-container .ag-row", name, attribute="row-index")
        commit = store["parents"][name]["commit"][:6]
        wait_for_cells(ui_page, index, commit, f"{exp['sr']:g}", f"{exp['l2']:g}")
    assert "Send your first trace" not in ui_page.find_element(By.TAG_NAME, "body").text  # not the GenAI overview
    # the UI's "Model training" mode (workflowType in the URL): its side bar, not the GenAI one's traces and judges
    side_bar = wait_for(ui_page, "nav, aside", "Runs", "Models", "Model registry")
    assert "Judges" not in side_bar and "Evaluation runs" not in side_bar, side_bar
    screenshot(ui_page, tmp_path, "runs")


def test_compare_view_shows_both_pipeline_runs(ui_page, server, store, tmp_path):
    from selenium.webdriver.common.by import By

    runs = [p["run_id"] for p in store["parents"].values()]
    ui_page.get(f"{server['base']}/#/compare-runs?runs={json.dumps(runs)}&experiments={json.dumps(['1'])}")
    wait_for(ui_page, "h1, h2", "Comparing 2 Runs")
    wait_for(ui_page, "table", *runs, *EXPERIMENTS)  # the run details: a column per run, its id and name
    click(ui_page, "[role='switch']")  # the parameters' "Show diff only": vla.seed
    wait_for(ui_page, "table", "vla.seed")
    title = ui_page.find_element(By.XPATH, "//*[normalize-space(text())='Run details']")
    ui_page.execute_script("arguments[0].scrollIntoView()", title)
    screenshot(ui_page, tmp_path, "compare")


def test_registry_pages_show_the_champion_and_its_metrics(ui_page, server, tmp_path):
    from selenium.webdriver.common.by import By

    model = f"{server['base']}/#/models/lapla-planner"
    ui_page.get(model)
    wait_for(ui_page, "tr, [role='row']", "Version 2", "@ champion")  # v2 (the better success rate) is the champion
    screenshot(ui_page, tmp_path, "model")
    ui_page.get(f"{model}/versions/2")
    wait_for(ui_page, "body", "Version 2", "@ champion", "closed-loop SR 70.00 %")  # with the description's numbers
    screenshot(ui_page, tmp_path, "version")
    # the version's metrics are its logged model's: the version page links to it ("Source Model")
    click(ui_page, '[data-testid="source-model-link"]')
    for metric, value in (
        ("closed_loop/success_rate", "70"),
        ("closed_loop/fault_collision_rate", "4"),
        ("closed_loop/offroad_rate", "3.33"),
        ("closed_loop/route_completion", "81.2"),
        ("open_loop/uniad/l2_3s", "1.4"),
    ):  # a row of the metrics table each: name, value
        wait_for(ui_page, "[role='row']", metric, value)
    first = ui_page.find_element(By.XPATH, "//*[@role='row'][.//*[text()='closed_loop/fault_collision_rate']]")
    ui_page.execute_script("arguments[0].scrollIntoView({block: 'center'})", first)
    screenshot(ui_page, tmp_path, "logged_model")


# ------------------------------------------------------------------ make ui itself


def test_make_ui_refuses_a_store_without_runs(tmp_path, monkeypatch, capsys):
    from mlflow.tracking import MlflowClient

    monkeypatch.setattr(ui, "start_server", lambda *a, **k: pytest.fail("a server was started"))
    store = tmp_path / "mlflow.db"
    assert ui.main(["--store", str(store)]) == 1
    assert f"no MLflow store at {store}: run `make repro` first" in capsys.readouterr().err
    assert not store.exists()  # nothing created
    fresh_store(tmp_path)
    assert ui.main(["--store", str(store)]) == 1
    assert f"{store} has no experiment 'lapla'" in capsys.readouterr().err
    MlflowClient(f"sqlite:///{store}").create_experiment("lapla")
    assert ui.main(["--store", str(store)]) == 1
    assert f"experiment 'lapla' in {store} has no runs" in capsys.readouterr().err


def test_ctrl_c_stops_the_server_and_every_process_it_started(server):
    """The last test of the module: it stops the module's server."""
    import psutil

    proc = server["proc"]
    assert proc.poll() is None and len(server["children"]) >= 2  # `mlflow server` and its uvicorn worker
    proc.send_signal(signal.SIGINT)
    assert proc.wait(60) == 0
    server["reader"].join(10)
    assert "ui: stopping the MLflow server\n" in server["output"]
    gone, alive = psutil.wait_procs(server["children"], timeout=10)
    assert not alive, f"left running: {[p.cmdline() for p in alive]}"
