#!/usr/bin/env bash
# The review app's browser tests (tests/test_review.py) drive Debian's chromium with Playwright.
# Playwright's own browser download is never used (no internet besides the package registries).
# Run as root (CI containers) or with sudo; a no-op when chromium is already there.
set -euo pipefail
CHROMIUM="${CLVIT_CHROMIUM:-/usr/bin/chromium}"
if [ -x "$CHROMIUM" ]; then
  exit 0
fi
SUDO=""
if [ "$(id -u)" != "0" ]; then SUDO="sudo"; fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -q
$SUDO apt-get install -y -q --no-install-recommends chromium fonts-liberation  # fonts: readable screenshots
"$CHROMIUM" --version
