"""Retake the dashboard screenshot set in docs/ from a grid run on a live Prefect server.

    pip install selenium            # plus the Debian packages chromium and chromium-driver
    python docs/screenshot.py --ui http://127.0.0.1:4200 --run FLOW_RUN_ID --out-dir docs

Writes ``dashboard-runs.png`` (the runs list), ``dashboard-grid.png`` (the grid's run page with
its log: per-cell scores, done/total and the ETA), ``dashboard-progress.png`` (its progress
artifact), ``dashboard-scores.png`` (the score table), ``dashboard-figures.png`` (the figures
with their legends) and, for a grid with RiskWorld cells, ``dashboard-riskworld.png``. The
artifacts are found through the API by the run's id, so no page has to be clicked through.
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
    "grid-scores": "dashboard-scores.png",
    "grid-figures": "dashboard-figures.png",
    "riskworld-study": "dashboard-riskworld.png",
}
FIRST_VISIT_BUTTONS = ("Skip", "Not now", "Close", "Dismiss", "No thanks")


def run_artifacts(ui: str, run_id: str) -> list[dict[str, Any]]:
    """The run's artifacts (newest first) from the REST API the dashboard itself reads."""
    body = json.dumps({"artifacts": {"flow_run_id": {"any_": [run_id]}}, "sort": "CREATED_DESC", "limit": 200}).encode()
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


def shoot(driver: Any, url: str, out: Path, settle: float = 6.0) -> Path:
    driver.get(url)
    time.sleep(settle)
    driver.save_screenshot(str(out))
    print(f"{out}  ←  {url}")
    return out


def screenshot_set(ui: str, run_id: str, out_dir: Path, width: int = 1500, height: int = 1250) -> list[Path]:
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
    finally:
        driver.quit()
    return written


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ui", default="http://127.0.0.1:4200", help="the dashboard's address (no /api)")
    p.add_argument("--run", required=True, help="the grid's flow-run id")
    p.add_argument("--out-dir", type=Path, default=Path("docs"))
    a = p.parse_args()
    screenshot_set(a.ui.rstrip("/"), a.run, a.out_dir)


if __name__ == "__main__":
    main()
