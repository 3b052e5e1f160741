"""The one place that says which Chromium the browser tests drive: Debian's (Playwright's own
browser download does not work here; `make test` installs the package when it is missing)."""
import os

#: the executable (override with LISC_CHROMIUM)
CHROMIUM = os.environ.get("LISC_CHROMIUM", "/usr/bin/chromium")
#: headless in a container: no sandbox, no GPU (software WebGL through SwiftShader)
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run",
                 "--enable-unsafe-swiftshader"]


def launch(playwright):
    """Debian's Chromium, headless, through Playwright."""
    return playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
