"""Debian's Chromium for the browser tests (Playwright must not download its own)."""

CHROMIUM = "/usr/bin/chromium"
# Without the background-networking flags Chromium keeps dialling hosts that this
# machine's closed network refuses.
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-quic",
]


def requires_chromium():
    """Skip, saying how to install it, where Debian's Chromium is absent."""
    import os

    import pytest

    return pytest.mark.skipif(
        not os.path.exists(CHROMIUM),
        reason=f"{CHROMIUM} is absent (Debian: apt-get install -y chromium)",
    )


def launch_chromium(playwright):
    """Headless Debian Chromium driven by Playwright (which must not fetch its own)."""
    return playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
