"""The live page's cost to the live loop: benchmarks/liveloop.py's CPU per message with a headless
chromium connected to ``companion run --http`` against without the page.

    python benchmarks/web.py [--pairs N] [--seconds S] [--rate-hz R]

Runs without / with the browser in alternation (the machine's load drifts), each as
benchmarks/liveloop.py measures: the simulator in its own process at real time, the companion's
service in this one, CPU of this process (parsing, alignment, solving every 5 s, publishing and,
with the page, serving it: its live documents every 0.5 s and a calibration view per solve).
The browser runs in its own processes (Debian's chromium through /usr/bin/chromedriver) and
talks only to 127.0.0.1.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import liveloop as live  # noqa: E402


def open_browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    os.environ["SE_OFFLINE"] = "true"
    opts = webdriver.ChromeOptions()
    opts.binary_location = "/usr/bin/chromium"
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--no-first-run", "--disable-background-networking",
                "--disable-component-update", "--proxy-server=http://127.0.0.1:9",
                "--host-resolver-rules=MAP * ~NOTFOUND , EXCLUDE 127.0.0.1"):
        opts.add_argument(arg)
    return webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=opts)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rate-hz", type=float, default=50.0)
    a = ap.parse_args()
    driver = open_browser()
    rows = {"without the page": [], "browser connected": []}
    try:
        for _ in range(a.pairs):
            rows["without the page"].append(asyncio.run(live.measure(a.rate_hz, a.seconds)))
            rows["browser connected"].append(asyncio.run(live.measure(
                a.rate_hz, a.seconds, page=driver.get)))
            updates = driver.execute_script(
                "return document.getElementById('updated').dataset.updates")
            print(f"pair done; the page took {updates} live updates", flush=True)
    finally:
        driver.quit()
    print(f"| {a.rate_hz:.0f} Hz streams, {a.seconds:.0f} s each | runs | messages/s | "
          "CPU µs/message (median) | each run | latency median µs |")
    print("|---|---|---|---|---|---|")
    med = {}
    for name, rs in rows.items():
        cpu = [r["cpu_us_per_message"] for r in rs]
        med[name] = statistics.median(cpu)
        print(f"| {name} | {len(rs)} | {statistics.median(r['messages_per_s'] for r in rs):.0f} | "
              f"{med[name]:.0f} | {' / '.join(f'{c:.0f}' for c in cpu)} | "
              f"{statistics.median(r['latency_median_us'] for r in rs):.0f} |")
    ratio = med["browser connected"] / med["without the page"]
    print(f"\nwith the browser / without: {ratio:.3f} ({100 * (ratio - 1):+.1f} %)")


if __name__ == "__main__":
    main()
