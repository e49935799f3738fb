"""The explorer as a user sees it: JupyterLab on 127.0.0.1, notebook 00 opened in headless
Chromium (Debian's ``chromium``, driven by Playwright through ``executable_path``; no
browser download), every cell run from the Run menu. It asserts no cell error, no image
outside the panel in the explorer's cell, a gain slider's track at least 150 px wide, and
a redrawn plot after the slider is dragged with the mouse and moved with the keyboard.
A screenshot of the panel is saved (``QUADJAX_ARTIFACTS``, default the test's folder; with
``QUADJAX_DOCS_SCREENSHOT=1`` also docs/explorer.png). Every process it starts is stopped.

Skipped, in one line saying why, only where no browser can be installed (no
``/usr/bin/chromium``, or Playwright or JupyterLab missing).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
#: Chromium on a closed network: no background connections, no sandbox as root.
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync"]  # fmt: skip
TRACK_MIN_PX = 150
RUN_ALL_S = float(os.environ.get("QUADJAX_BROWSER_RUN_S", 300))


def _missing() -> str | None:
    if not Path(CHROMIUM).exists():
        return "no chromium (.ci/run installs Debian's: apt-get install -y chromium)"
    for module in ("playwright", "jupyterlab"):
        try:
            __import__(module)
        except ImportError:
            return f"no {module} (pip install '.[test]')"
    return None


pytestmark = [pytest.mark.xdist_group("browser")]
if reason := _missing():
    pytestmark.append(pytest.mark.skip(reason=f"browser test skipped: {reason}"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """A JupyterLab server on 127.0.0.1 serving a copy of notebook 00; stopped (with its
    kernels: the whole process group) when the tests are done."""
    home = tmp_path_factory.mktemp("lab")
    shutil.copy(ROOT / "notebooks" / "00_explore.ipynb", home / "00_explore.ipynb")
    port, token = _free_port(), "quadjax-browser-test"
    labconfig = home / "cfg" / "labconfig"
    labconfig.mkdir(parents=True)
    (labconfig / "page_config.json").write_text(  # no news prompt over the panel
        '{"disabledExtensions": {"@jupyterlab/apputils-extension:announcements": true}}'
    )
    env = dict(os.environ, QUADJAX_NOTEBOOK_SMALL="1", JUPYTER_CONFIG_DIR=str(home / "cfg"),
               JUPYTER_RUNTIME_DIR=str(home / "rt"), PYTHONPATH=str(ROOT))  # fmt: skip
    env.pop("MPLBACKEND", None)  # the kernel's own inline backend, as a user has it
    cmd = [sys.executable, "-m", "jupyter", "lab", "--no-browser", "--allow-root",
           "--ip=127.0.0.1", f"--port={port}", f"--IdentityProvider.token={token}",
           f"--ServerApp.root_dir={home}", f"--LabApp.workspaces_dir={home / 'ws'}",
           "--LabApp.news_url=", "--ServerApp.terminals_enabled=False"]  # fmt: skip
    log = open(home / "lab.log", "w")  # noqa: SIM115 - closed below
    proc = subprocess.Popen(cmd, cwd=home, env=env, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                if proc.poll() is not None:
                    pytest.fail("jupyter lab exited:\n" + (home / "lab.log").read_text()[-2000:])
                time.sleep(0.5)
        yield f"http://127.0.0.1:{port}/lab/tree/00_explore.ipynb?token={token}", home
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        log.close()


_KERNEL_IDLE = """() => /\\|\\s*Idle/.test(
    (document.getElementById('jp-main-statusbar') || {}).textContent || '')"""
_STARTED = """() => [...document.querySelectorAll('.jp-CodeCell .jp-InputPrompt')]
    .some(e => /\\[(\\*|\\d+)\\]/.test(e.textContent))"""
_DONE = """() => {
    const p = [...document.querySelectorAll('.jp-CodeCell .jp-InputPrompt')];
    return p.length > 0 && p.every(e => /\\[\\d+\\]/.test(e.textContent))
        && /\\|\\s*Idle/.test(
            (document.getElementById('jp-main-statusbar') || {}).textContent || '');
}"""


def _run_all(page):
    """Run > Run All Cells once the kernel says it is idle in the status bar (the kernel's
    own report: the toolbar's indicator can read idle before the kernel is connected);
    asked again if no cell has started within a minute."""
    page.locator(".jp-Notebook").wait_for(timeout=120_000)
    for _attempt in range(3):
        page.wait_for_function(_KERNEL_IDLE, timeout=120_000)
        time.sleep(2)
        page.locator(".lm-MenuBar-itemLabel", has_text=re.compile(r"^Run$")).click()
        page.locator(".lm-Menu-itemLabel", has_text=re.compile(r"^Run All Cells$")).click()
        try:
            page.wait_for_function(_STARTED, timeout=60_000)
            break
        except Exception:  # noqa: BLE001 - the kernel was not ready after all: ask again
            continue
    page.wait_for_function(_DONE, timeout=RUN_ALL_S * 1000)
    time.sleep(2)
    page.wait_for_function(_DONE, timeout=60_000)


def _slider(page, label: str):
    box = page.locator(".widget-hslider", has=page.locator(
        ".widget-label", has_text=re.compile(rf"^{re.escape(label)}$")))  # fmt: skip
    return box.first


def _image_src(page) -> str:
    return page.locator("img.widget-image").first.get_attribute("src") or ""


def _changed(page, before: str, timeout_s: float = 30.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if _image_src(page) != before:
            return True
        time.sleep(0.05)
    return False


def test_notebook_00_in_a_real_browser(lab):
    from playwright.sync_api import sync_playwright

    url, home = lab
    artifacts = Path(os.environ.get("QUADJAX_ARTIFACTS", home))
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.goto(url, timeout=120_000)
            try:
                _run_all(page)
            except Exception:
                page.screenshot(path=str(artifacts / "run_all_failed.png"))  # what it showed
                texts = page.locator(".jp-OutputArea-output").all_inner_texts()
                (artifacts / "run_all_failed.txt").write_text("\n----\n".join(texts))
                raise

            outputs = page.locator(".jp-OutputArea-output").all_inner_texts()
            errors = [o for o in outputs if "Traceback (most recent call last)" in o
                      or re.search(r"^\w+Error\b", o, re.M)]  # fmt: skip
            assert not errors, errors[0][:2000]
            # every widget rendered (the explorer and the sweep dashboard's ipympl canvas)
            broken = [o for o in outputs if "Error displaying widget" in o]
            assert not broken, broken[0][:500]

            # the explorer's cell: its only image is the panel's own
            cell = page.locator(".jp-CodeCell", has_text="quadjax.explore(").first
            images = cell.locator(".jp-OutputArea img")
            inside = cell.locator(".jp-OutputArea .jupyter-widgets img")
            assert images.count() == inside.count() == 1, (images.count(), inside.count())

            slider = _slider(page, "c2 x")
            slider.scroll_into_view_if_needed()
            track = slider.locator(".slider-container").bounding_box()
            assert track is not None and track["width"] >= TRACK_MIN_PX, track

            handle = slider.locator(".noUi-handle").bounding_box()
            assert handle is not None
            before = _image_src(page)
            x, y = handle["x"] + handle["width"] / 2, handle["y"] + handle["height"] / 2
            page.mouse.move(x, y)
            page.mouse.down()
            page.mouse.move(x + 60, y, steps=6)
            page.mouse.up()
            assert _changed(page, before), "the plot did not change after a mouse drag"

            before = _image_src(page)
            slider.locator(".noUi-handle").focus()
            page.keyboard.press("ArrowRight")
            assert _changed(page, before), "the plot did not change after a key press"

            page.set_viewport_size({"width": 1400, "height": 2600})  # the whole panel in view
            panel = cell.locator(".jp-OutputArea .jupyter-widgets").first
            panel.scroll_into_view_if_needed()
            time.sleep(1)
            shot = artifacts / "explorer.png"
            panel.screenshot(path=str(shot))
            if os.environ.get("QUADJAX_DOCS_SCREENSHOT") == "1":
                shutil.copy(shot, ROOT / "docs" / "explorer.png")
        finally:
            browser.close()
