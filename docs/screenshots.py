"""Render pages of the built site in headless Chromium and keep the screenshots.

``python docs/screenshots.py docs/_build/html`` writes ``_screenshots/index.png`` (the
front page) and ``_screenshots/gallery.png`` (the first page of the example gallery)
inside the site, after ``make docs`` has built it. The browser reads the files from disk
(``file://``) with its network features off, so what it shows is what the site holds.

Without a Chromium on the machine it prints one line saying so and exits 0: the
screenshots are a check for a person to look at, not a condition of the build. A browser
that is there but fails, or writes no image, is an error (exit status 1).
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

#: Each screenshot: the page it shows (relative to the site's root) and the window's
#: height in pixels (the gallery page is taller, so that its figure is in the picture).
PAGES = {"index.png": ("index.html", 900),
         "gallery.png": ("auto_examples/plot_dumbbell_orbit.html", 2000)}

#: Flags that keep the browser off the network and out of the user's profile.
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run",
         "--hide-scrollbars")

#: Seconds one page may take to render.
TIMEOUT_S = 90

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def find_browser() -> str | None:
    """The Chromium executable, or None.

    Returns
    -------
    str or None
        The first of ``chromium``, ``chromium-browser``, ``google-chrome`` on the path.
    """
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    return None


def screenshot(browser: str, page: Path, out: Path, height: int = 900) -> None:
    """Render ``page`` into the PNG ``out``.

    Parameters
    ----------
    browser : str
        The Chromium executable.
    page : pathlib.Path
        An HTML file of the built site.
    out : pathlib.Path
        The PNG to write.
    height : int
        The window's height, px (its width is 1280).

    Raises
    ------
    RuntimeError
        When the browser fails or writes no PNG.
    """
    with tempfile.TemporaryDirectory(prefix="tetherocp-chromium-") as profile:
        cmd = [browser, *FLAGS, f"--window-size=1280,{height}", f"--user-data-dir={profile}",
               f"--screenshot={out}",
               page.resolve().as_uri()]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT_S,
                              stdin=subprocess.DEVNULL)
    if done.returncode != 0 or not out.is_file() or out.read_bytes()[:8] != PNG_MAGIC:
        tail = (done.stderr or "").strip().splitlines()[-3:]
        raise RuntimeError(f"{browser} did not render {page} (exit {done.returncode}): "
                           + " | ".join(tail))


def main(argv: list[str] | None = None) -> int:
    """Take the screenshots of a built site.

    Parameters
    ----------
    argv : list of str, optional
        The command line (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        The exit status.
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("site", type=Path, help="the built HTML site (docs/_build/html)")
    args = parser.parse_args(argv)
    browser = find_browser()
    if browser is None:
        print("screenshots skipped: no chromium on this machine (apt-get install chromium)")
        return 0
    folder = args.site / "_screenshots"
    folder.mkdir(exist_ok=True)
    try:
        for name, (page, height) in PAGES.items():
            if not (args.site / page).is_file():
                raise RuntimeError(f"{args.site / page} is not in the built site")
            screenshot(browser, args.site / page, folder / name, height)
            print(f"screenshot: {folder / name}")
    except (RuntimeError, subprocess.TimeoutExpired) as err:
        print(f"screenshots failed: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
