#!/usr/bin/env python3
"""What the lab console costs: a running scan (issue 13: at most 2 % of its
wall time), and its page load (at most 300 ms).

The scan's cost is measured as tests/service/api_under_load.rs measures its
pollers: the same reference capture on the real-time simulated rig, timed
by the daemon (the job's created_at to finished_at), without a browser and
with the console open in headless Chromium, alternately, ROUNDS pairs.

With the console open the page does what it does beside any scan: its
live view asks the health check once a second whose the camera is, its
scan panel follows the capture's event stream and fetches its latest
frame as a thumbnail twice a second.

The page load is the time from navigation start to the load event in a
fresh headless Chromium session (chromedriver), PAGE_LOADS times, while
no scan runs.

Prints one JSON line per measurement and a summary with the load average;
it asserts nothing.

    cargo build --features aravis,v4l
    scripts/measure-console-cost.py [target/debug/scatterscan] [ROUNDS] [PAGE_LOADS]

ROUNDS 0 measures the page load alone.
"""

import datetime
import json
import os
import subprocess
import sys
import tempfile
import time
import urllib.request

BIN = sys.argv[1] if len(sys.argv) > 1 else "target/debug/scatterscan"
ROUNDS = int(sys.argv[2]) if len(sys.argv) > 2 else 3
PAGE_LOADS = int(sys.argv[3]) if len(sys.argv) > 3 else 10
CHROMIUM = os.environ.get("CHROMIUM", "/usr/bin/chromium")
CHROMEDRIVER = os.environ.get("CHROMEDRIVER", "/usr/bin/chromedriver")
# The browser tests' options (tests/service/console.rs).
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                 "--window-size=1500,1000"]

# tests/service/api_under_load.rs's rig: 322 frames, about 20 s.
CONFIG = """
[server]
state_dir = "{state}"

[capture]
default_roi_size = 32
margin_mm = 0.0
exposures_s = [0.05, 0.1]
settle_s = 0.0

[sim]
clock = "realtime"
"""


def request(base, method, path, body=None):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(base + path, data=data, method=method)
    if data is not None:
        req.add_header("Content-Type", "application/json")
    with urllib.request.urlopen(req) as r:
        return json.loads(r.read() or b"null")


def instant(stamp):
    return datetime.datetime.fromisoformat(stamp.replace("Z", "+00:00"))


def capture(base):
    """One reference capture: its wall time by the daemon's clock, seconds."""
    job = request(base, "POST", "/v1/references", {})
    while job["state"] not in ("completed", "failed", "cancelled", "interrupted"):
        time.sleep(0.5)
        job = request(base, "GET", f"/v1/scans/{job['id']}")
    if job["state"] != "completed":
        raise SystemExit(f"capture {job['id']} ended {job['state']}: {job['error']}")
    frames = job["progress"]["frames_done"]
    return (instant(job["finished_at"]) - instant(job["created_at"])).total_seconds(), frames


# The page load and where it went: the page's own response, DOM ready,
# and each file's request start and end (ms from navigation start).
TIMING_SCRIPT = """
const n = performance.getEntriesByType('navigation')[0];
const files = performance.getEntriesByType('resource').map((r) =>
  [r.name.replace(location.origin, ''), Math.round(r.startTime), Math.round(r.responseEnd)]);
return { load_ms: n.loadEventEnd - n.startTime, response_end_ms: Math.round(n.responseEnd),
         dom_content_loaded_ms: Math.round(n.domContentLoadedEventEnd), files };
"""


def page_loads(base, root):
    """Navigation start to load event, ms, in PAGE_LOADS fresh browsers."""
    port = 9515 + os.getpid() % 1000
    driver = subprocess.Popen([CHROMEDRIVER, f"--port={port}"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wd = f"http://127.0.0.1:{port}"
    try:
        time.sleep(1)
        loads = []
        for i in range(PAGE_LOADS):
            caps = {"capabilities": {"alwaysMatch": {"goog:chromeOptions": {
                "binary": CHROMIUM, "args": [*CHROMIUM_ARGS, f"--user-data-dir={root}/wd{i}"]}}}}
            session = request(wd, "POST", "/session", caps)["value"]["sessionId"]
            try:
                request(wd, "POST", f"/session/{session}/url", {"url": base + "/"})
                timing = request(wd, "POST", f"/session/{session}/execute/sync", {
                    "script": TIMING_SCRIPT, "args": []})["value"]
            finally:
                request(wd, "DELETE", f"/session/{session}")
            loads.append(timing["load_ms"])
            print(json.dumps({**timing, "load": os.getloadavg()[0]}), flush=True)
        return loads
    finally:
        driver.terminate()
        driver.wait()


def main():
    with tempfile.TemporaryDirectory() as root:
        config = os.path.join(root, "config.toml")
        with open(config, "w") as f:
            f.write(CONFIG.format(state=os.path.join(root, "sessions")))
        serve = subprocess.Popen(
            [BIN, "serve", "--listen", "127.0.0.1:0", "--config", config],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        try:
            for line in serve.stdout:
                if line.startswith("listening on "):
                    base = line.removeprefix("listening on ").strip()
                    break
            loads = [os.getloadavg()[0]]
            page = sorted(page_loads(base, root))
            loads.append(os.getloadavg()[0])
            runs = {"without": [], "with console": []}
            for _ in range(ROUNDS):
                for case in runs:
                    browser = None
                    if case == "with console":
                        browser = subprocess.Popen(
                            [CHROMIUM, *CHROMIUM_ARGS, f"--user-data-dir={root}/chromium",
                             "--remote-debugging-port=0", base + "/"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                        # The page loaded and its live view running.
                        time.sleep(5)
                    try:
                        seconds, frames = capture(base)
                    finally:
                        if browser:
                            browser.terminate()
                            browser.wait()
                    runs[case].append(seconds)
                    loads.append(os.getloadavg()[0])
                    print(json.dumps({"case": case, "seconds": seconds, "frames": frames,
                                      "load": loads[-1]}), flush=True)
            # ROUNDS 0: the page load alone.
            mean = {case: sum(v) / len(v) for case, v in runs.items() if v}
            print(json.dumps({
                "mean_seconds": mean,
                "cost": mean["with console"] / mean["without"] - 1 if mean else None,
                "page_load_ms_median": page[len(page) // 2],
                "page_load_ms_range": [page[0], page[-1]],
                "load_min": min(loads), "load_max": max(loads),
            }))
        finally:
            serve.terminate()
            serve.wait()


main()
