"""The report page as a browser shows it: headless Chromium (Debian's `chromium`) loads index.html and
a probe script, added to a copy of the page, reports what it finds; skipped where no browser is installed."""

import json
import re
import shutil
import subprocess

import pytest

from report.test_report import make_run
from tvaudit.report import write_report

BROWSER = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
PROBE = """<script>
const out = {};
const images = [...document.images];
out.images = images.length;
out.decoded = images.filter(i => i.complete && i.naturalWidth > 0).length;
out.wide = [...document.querySelectorAll("img, figure")].filter(e => e.getBoundingClientRect().right > innerWidth + 1)
  .length;
out.overflow = document.documentElement.scrollWidth > innerWidth;
const links = [...document.querySelectorAll("nav a")].map(a => a.getAttribute("href").slice(1));
out.links = links.length;
out.dangling = links.filter(id => !document.getElementById(id));
out.empty = [...document.querySelectorAll("section")].filter(s => s.children.length < 2).map(s => s.id);
out.details_closed = [...document.querySelectorAll("details")].every(d => !d.open);
out.h1 = document.querySelector("h1").textContent;
document.body.insertAdjacentHTML("beforeend", "<pre id='probe'>" + JSON.stringify(out) + "</pre>");
</script>"""


pytestmark = pytest.mark.skipif(BROWSER is None, reason="no headless Chromium here (apt-get install chromium)")


def probe(page, tmp_path, width):
    copy = tmp_path / f"probe-{width}.html"
    copy.write_text(page.replace("</body>", PROBE + "</body>"))
    proc = subprocess.run([BROWSER, "--headless", "--no-sandbox", "--disable-gpu", "--dump-dom",
                           f"--window-size={width},900", "--virtual-time-budget=5000", copy.as_uri()],
                          capture_output=True, text=True, timeout=120)
    found = re.search(r"<pre id=\"probe\">(.*?)</pre>", proc.stdout, re.S)
    assert found, proc.stdout[-2000:] + proc.stderr[-2000:]
    return json.loads(found.group(1).replace("&quot;", '"'))


@pytest.mark.slow
@pytest.mark.parametrize("width", [1280, 800])
def test_the_page_in_a_browser(tmp_path, width):
    run, _ = make_run(tmp_path)
    page = write_report(run).read_text()
    seen = probe(page, tmp_path, width)
    assert seen["images"] == 5 and seen["decoded"] == 5  # every embedded figure decodes
    assert seen["wide"] == 0 and not seen["overflow"]  # nothing wider than the window (tables scroll inside)
    assert seen["links"] >= 6 and seen["dangling"] == []  # every contents entry goes somewhere
    assert seen["empty"] == [] and seen["details_closed"]
    assert seen["h1"] == "tvaudit audit: phase1"
