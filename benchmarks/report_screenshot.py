"""Open an ``optcal report`` page in headless Chromium and save a screenshot of it.

    python benchmarks/report_screenshot.py [OUT_DIR]      # default: ./report_screenshot

Designs paper_4dof (n = 10, O1s = 0.934), writes ``report.html`` and ``report.png`` (a full-height
screenshot) into OUT_DIR and prints the time each step took. Needs Debian's ``chromium``
(``apt-get install -y chromium``); exits 2 with a message when it is absent. Chromium runs with
``--headless --no-sandbox --disable-gpu`` and no network access of its own.
"""

import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import optcal as oc
from optcal.report import write_report

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--hide-scrollbars", "--force-device-scale-factor=1"]


def screenshot(html_path, png_path, width=1200, height=2600, timeout=120):
    """Screenshot of a local HTML file by headless Chromium; returns the PNG path."""
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        raise FileNotFoundError("chromium is not installed (apt-get install -y chromium)")
    with tempfile.TemporaryDirectory(prefix="optcal_chromium_") as profile:
        cmd = [browser, *FLAGS, f"--user-data-dir={profile}", f"--window-size={width},{height}",
               f"--screenshot={png_path}", Path(html_path).resolve().as_uri()]
        subprocess.run(cmd, check=True, capture_output=True, timeout=timeout)
    if not Path(png_path).is_file():
        raise RuntimeError("chromium wrote no screenshot")
    return png_path


def main(argv):
    out = Path(argv[0] if argv else "report_screenshot")
    out.mkdir(parents=True, exist_ok=True)
    problem = oc.load_problem("paper_4dof")
    t = time.perf_counter()
    result = oc.design(problem, 10, 0.934, "proposed", rng=0)
    t_design = time.perf_counter() - t
    t = time.perf_counter()
    html = write_report(out / "report.html", problem, result)
    t_report = time.perf_counter() - t
    t = time.perf_counter()
    try:
        screenshot(out / "report.html", out / "report.png")
    except FileNotFoundError as exc:
        print(exc, file=sys.stderr)
        return 2
    t_shot = time.perf_counter() - t
    size = (out / "report.png").stat().st_size
    print(f"design {t_design:.1f} s, report {t_report:.2f} s ({len(html) // 1024} KB), "
          f"chromium screenshot {t_shot:.1f} s ({size // 1024} KB): {out / 'report.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
