"""A report page in a real headless browser (Chromium): a screenshot, and which tables overflow.

:func:`check_page` loads a copy of the page with a small measuring script added at its end
(``--dump-dom`` prints the page after its scripts ran) and reads back, for every table, its
laid-out width against the width of the box it sits in, and the page's width against the
window's; then it takes a screenshot of the whole page. It needs a Chromium (or Chrome)
binary: :func:`find_browser` looks for one on PATH (``COSIM_BROWSER`` names one elsewhere);
without one it raises :class:`NoBrowser`, which a test turns into a skip.

    python -m cosim.jobs.report_browser DIR/report.html [--screenshot shot.png] [--width 1280]

prints what it measured and exits 1 when a table or the page overflows.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

__all__ = ["NoBrowser", "find_browser", "check_page", "BROWSERS"]

BROWSERS = ("chromium-headless-shell", "chromium", "chromium-browser", "google-chrome",
            "google-chrome-stable", "chrome")
MAX_SHOT_PX = 16_000  # the tallest screenshot taken (a longer page is cut there)

_MEASURE = """<script>(function(){
var de=document.documentElement, out={viewport:window.innerWidth, page_width:de.scrollWidth,
 page_height:de.scrollHeight, tables:[]};
document.querySelectorAll('table').forEach(function(t,i){var box=t.parentElement;
 out.tables.push({index:i, width:t.scrollWidth, box:box.clientWidth,
  right:Math.round(t.getBoundingClientRect().right), rows:t.rows.length,
  head:(t.rows.length?t.rows[0].innerText:'').slice(0,80)});});
var imgs=[];document.querySelectorAll('img').forEach(function(m){imgs.push(m.naturalWidth);});
out.images=imgs;
var pre=document.createElement('pre');pre.id='cosim-check';pre.textContent=JSON.stringify(out);
document.body.appendChild(pre);})();</script>"""


class NoBrowser(RuntimeError):
    """No Chromium-like browser could be found or started."""


def find_browser() -> str:
    """The browser binary: ``$COSIM_BROWSER``, else the first of :data:`BROWSERS` on PATH."""
    named = os.environ.get("COSIM_BROWSER")
    if named:
        if shutil.which(named) or Path(named).is_file():
            return shutil.which(named) or named
        raise NoBrowser(f"COSIM_BROWSER={named!r} is not an executable")
    for name in BROWSERS:
        found = shutil.which(name)
        if found:
            return found
    raise NoBrowser("no headless browser on PATH (looked for " + ", ".join(BROWSERS) +
                    "; Debian: apt-get install chromium-headless-shell)")


def _run(browser: str, args: list[str], profile: str, timeout_s: float) -> str:
    cmd = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
           "--no-first-run", f"--user-data-dir={profile}", *args]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise NoBrowser(f"{browser} did not run: {exc}") from None
    if done.returncode != 0:
        raise NoBrowser(f"{browser} exited {done.returncode}: {done.stderr.strip()[-400:]}")
    return done.stdout


def check_page(html_path: str | Path, screenshot: str | Path | None = None,
               width: int = 1280, timeout_s: float = 90.0) -> dict:
    """Lay ``html_path`` out in a ``width``-pixel window; return what was measured:
    ``viewport``, ``page_width``, ``page_height``, ``tables`` (index, width, box, right, rows,
    head), ``images`` (natural widths, 0 for one that did not decode), ``overflowing`` (the
    tables wider than their box or reaching past the window), ``page_overflows`` and
    ``screenshot`` (its path, when asked for)."""
    html_path = Path(html_path).resolve()
    browser = find_browser()
    with tempfile.TemporaryDirectory(prefix="cosim-browser-") as tmp:
        probe = Path(tmp) / "page.html"
        text = html_path.read_text()
        cut = text.rfind("</body>")
        probe.write_text(text[:cut] + _MEASURE + text[cut:] if cut >= 0 else text + _MEASURE)
        dom = _run(browser, [f"--window-size={width},900", "--virtual-time-budget=5000",
                             "--dump-dom", probe.as_uri()], str(Path(tmp) / "p1"), timeout_s)
        found = re.search(r'<pre id="cosim-check">(.*?)</pre>', dom, re.S)
        if not found:
            raise NoBrowser(f"{browser} printed no measurement (its output began "
                            f"{dom[:200]!r})")
        import html as html_mod

        out = json.loads(html_mod.unescape(found.group(1)))
        out["overflowing"] = [t for t in out["tables"]
                              if t["width"] > t["box"] + 1 or t["right"] > out["viewport"] + 1]
        out["page_overflows"] = out["page_width"] > out["viewport"] + 1
        if screenshot is not None:
            shot = Path(screenshot).resolve()
            height = min(int(out["page_height"]) + 20, MAX_SHOT_PX)
            _run(browser, [f"--window-size={width},{height}", "--virtual-time-budget=5000",
                           f"--screenshot={shot}", html_path.as_uri()], str(Path(tmp) / "p2"),
                 timeout_s)
            if not shot.exists() or shot.stat().st_size == 0:
                raise NoBrowser(f"{browser} wrote no screenshot to {shot}")
            out["screenshot"] = str(shot)
    out["browser"] = browser
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m cosim.jobs.report_browser",
                                description="check a report page in a headless browser")
    p.add_argument("html", help="report.html (or compare.html)")
    p.add_argument("--screenshot", default=None, metavar="PNG", help="write a full-page PNG")
    p.add_argument("--width", type=int, default=1280, help="window width in pixels (1280)")
    args = p.parse_args(argv)
    if not Path(args.html).is_file():
        print(f"report_browser: error: html: no such file (got {args.html})", file=sys.stderr)
        return 2
    try:
        res = check_page(args.html, args.screenshot, args.width)
    except NoBrowser as exc:
        print(f"report_browser: {exc}", file=sys.stderr)
        return 2
    print(f"{res['browser']}: window {res['viewport']} px, page {res['page_width']} x "
          f"{res['page_height']} px, {len(res['tables'])} tables, {len(res['images'])} images")
    for t in res["overflowing"]:
        print(f"  table {t['index']} overflows: {t['width']} px in a {t['box']} px box "
              f"({t['head']!r})")
    if res.get("screenshot"):
        print(f"  screenshot: {res['screenshot']}")
    return 1 if res["overflowing"] or res["page_overflows"] else 0


if __name__ == "__main__":
    sys.exit(main())
