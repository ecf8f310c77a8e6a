"""Screenshot a grid's flow-run page with its score-table artifact, for the docs.

    pip install selenium            # plus the Debian packages chromium and chromium-driver
    python docs/screenshot.py --ui http://127.0.0.1:4200 --run FLOW_RUN_ID --out docs/dashboard-grid.png

Not part of the tests or of the package: a helper for keeping docs/ in step with the dashboard.
"""

from __future__ import annotations

import argparse
import time


def screenshot(ui: str, run_id: str, out: str, table_out: str | None = None, width: int = 1500,
               height: int = 1250) -> None:
    from selenium import webdriver
    from selenium.webdriver.common.by import By

    options = webdriver.ChromeOptions()
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                f"--window-size={width},{height}"):
        options.add_argument(arg)
    options.binary_location = "/usr/bin/chromium"
    # the Debian driver: without it Selenium Manager would try to download one
    driver = webdriver.Chrome(options=options, service=webdriver.ChromeService("/usr/bin/chromedriver"))
    try:
        driver.get(f"{ui}/runs/flow-run/{run_id}")
        time.sleep(6)
        for xpath in ("//button[normalize-space(.)='Skip']", "//li[@id='artifacts']"):
            # the first-visit newsletter dialog, then the Artifacts tab
            for element in driver.find_elements(By.XPATH, xpath):
                driver.execute_script("arguments[0].click();", element)
                time.sleep(3)
                break
        driver.save_screenshot(out)
        if table_out:  # the score table artifact itself
            for element in driver.find_elements(By.XPATH, "//*[starts-with(normalize-space(text()),'grid-scores-')]"):
                driver.execute_script("arguments[0].click();", element)
                time.sleep(4)
                break
            driver.save_screenshot(table_out)
    finally:
        driver.quit()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ui", default="http://127.0.0.1:4200")
    p.add_argument("--run", required=True, help="the grid's flow-run id")
    p.add_argument("--out", default="docs/dashboard-grid.png")
    p.add_argument("--table-out", default="docs/dashboard-scores.png")
    a = p.parse_args()
    screenshot(a.ui, a.run, a.out, a.table_out)


if __name__ == "__main__":
    main()
