"""Retake the dashboard screenshot set in docs/ from a grid run on a live Prefect server.

    pip install selenium            # plus the Debian packages chromium and chromium-driver
    python docs/screenshot.py --ui http://127.0.0.1:4200 --run FLOW_RUN_ID --out-dir docs

Writes ``dashboard-runs.png`` (the runs list), ``dashboard-grid.png`` (the grid's run page with
its log: per-cell scores, done/total and the ETA), ``dashboard-progress.png`` (its progress
artifact), ``dashboard-paper.png`` (the scores in the paper's layout, with Table 6's layout
below where the grid swept k), ``dashboard-scores.png`` (the score table), ``dashboard-figures.png`` (the figures with their
legends), for a grid with RiskWorld cells ``dashboard-riskworld.png``, and with ``--cell KEY``
a cell's page: ``dashboard-cell.png`` (its top: score, models, learning curve) and
``dashboard-episode.png`` (its recorded episode). The artifacts are found through the API by
the run's id (a cell's page by its key's prefix), so no page has to be clicked through.
Prefect's first-visit dialog is dismissed on the first page. Not part of the tests or of the
package: a helper for keeping docs/ in step with the dashboard.
"""

from __future__ import annotations

import argparse
import json
import time
import urllib.request
from pathlib import Path
from typing import Any

#: artifact key prefix (the grid adds its own name after it) → screenshot file
ARTIFACT_SHOTS = {
    "grid-progress": "dashboard-progress.png",
    "grid-paper": "dashboard-paper.png",
    "grid-scores": "dashboard-scores.png",
    "grid-figures": "dashboard-figures.png",
    "riskworld-study": "dashboard-riskworld.png",
}
FIRST_VISIT_BUTTONS = ("Skip", "Not now", "Close", "Dismiss", "No thanks")


def run_artifacts(ui: str, run_id: str) -> list[dict[str, Any]]:
    """The run's artifacts (newest first) from the REST API the dashboard itself reads."""
    return _artifacts(ui, {"flow_run_id": {"any_": [run_id]}})


def keyed_artifacts(ui: str, prefix: str) -> list[dict[str, Any]]:
    """The artifacts whose key starts with ``prefix``, newest first (of any run)."""
    return _artifacts(ui, {"key": {"like_": f"{prefix}%"}})


def _artifacts(ui: str, where: dict[str, Any]) -> list[dict[str, Any]]:
    body = json.dumps({"artifacts": where, "sort": "CREATED_DESC", "limit": 200}).encode()
    request = urllib.request.Request(
        f"{ui}/api/artifacts/filter", data=body, headers={"Content-Type": "application/json"}
    )
    with urllib.request.urlopen(request, timeout=30) as response:
        return json.load(response)


def _driver(width: int, height: int) -> Any:
    from selenium import webdriver

    options = webdriver.ChromeOptions()
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--hide-scrollbars",
        f"--window-size={width},{height}",
    ):
        options.add_argument(arg)
    options.binary_location = "/usr/bin/chromium"
    # the Debian driver: without it Selenium Manager would try to download one
    return webdriver.Chrome(options=options, service=webdriver.ChromeService("/usr/bin/chromedriver"))


def dismiss_first_visit(driver: Any) -> bool:
    """Click away Prefect's first-visit dialog (a newsletter sign-up) if it is showing."""
    from selenium.webdriver.common.by import By

    for label in FIRST_VISIT_BUTTONS:
        for element in driver.find_elements(By.XPATH, f"//button[normalize-space(.)='{label}']"):
            driver.execute_script("arguments[0].click();", element)
            time.sleep(2)
            return True
    return False


def shoot(driver: Any, url: str, out: Path, settle: float = 6.0, at: str | None = None) -> Path:
    """Screenshot ``url``; with ``at``, first scroll the first element whose text starts with it
    to the top of the window (a section further down a long artifact)."""
    driver.get(url)
    time.sleep(settle)
    if at is not None and not scroll_to(driver, at):
        print(f"(no {at!r} on {url}: {out.name} shows the page's top)")
    driver.save_screenshot(str(out))
    print(f"{out}  ←  {url}")
    return out


def scroll_to(driver: Any, text: str) -> bool:
    from selenium.webdriver.common.by import By

    found = driver.find_elements(
        By.XPATH, f"//*[self::h1 or self::h2 or self::h3 or self::p][starts-with(normalize-space(.), {text!r})]"
    )
    if not found:
        return False
    driver.execute_script("arguments[0].scrollIntoView({block: 'start'});", found[0])
    time.sleep(1.5)
    return True


def screenshot_set(
    ui: str, run_id: str, out_dir: Path, cell: str | None = None, width: int = 1500, height: int = 1250
) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    artifacts = run_artifacts(ui, run_id)
    driver = _driver(width, height)
    written = []
    try:
        driver.get(f"{ui}/runs")  # the dialog shows on the first page only
        time.sleep(6.0)
        dismiss_first_visit(driver)
        written.append(shoot(driver, f"{ui}/runs", out_dir / "dashboard-runs.png"))
        written.append(shoot(driver, f"{ui}/runs/flow-run/{run_id}", out_dir / "dashboard-grid.png"))
        for prefix, name in ARTIFACT_SHOTS.items():
            match = next((a for a in artifacts if (a.get("key") or "").startswith(prefix)), None)
            if match is not None:
                written.append(shoot(driver, f"{ui}/artifacts/artifact/{match['id']}", out_dir / name))
            else:
                print(f"(no {prefix} artifact on run {run_id}: {name} not retaken)")
        if cell is not None:
            pages = keyed_artifacts(ui, cell)
            if not pages:
                print(f"(no artifact key starts with {cell!r}: the cell's page not taken)")
            else:
                url = f"{ui}/artifacts/artifact/{pages[0]['id']}"
                written.append(shoot(driver, url, out_dir / "dashboard-cell.png"))
                written.append(shoot(driver, url, out_dir / "dashboard-episode.png", at="An episode"))
    finally:
        driver.quit()
    return written


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ui", default="http://127.0.0.1:4200", help="the dashboard's address (no /api)")
    p.add_argument("--run", required=True, help="the grid's flow-run id")
    p.add_argument("--out-dir", type=Path, default=Path("docs"))
    p.add_argument(
        "--cell", help="a cell page's artifact key, or its start (e.g. cell-page-door-human-td3_bc-cabi-seed0)"
    )
    p.add_argument("--width", type=int, default=1500, help="the window's width in pixels (wide tables need more)")
    p.add_argument("--height", type=int, default=1250)
    a = p.parse_args()
    screenshot_set(a.ui.rstrip("/"), a.run, a.out_dir, a.cell, a.width, a.height)


if __name__ == "__main__":
    main()
