#!/usr/bin/env bash
# Installs what the browser test needs: Debian's chromium (Playwright's own browser download
# cannot work offline; the Python package drives /usr/bin/chromium). Never fails the build:
# when chromium cannot be installed the browser test skips itself loudly.
set -u
if [ -x /usr/bin/chromium ]; then exit 0; fi
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
  echo "installing Debian chromium for the browser test..." >&2
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium) >/tmp/navtest-chromium-install.log 2>&1 \
    || echo "WARNING: chromium could not be installed (see /tmp/navtest-chromium-install.log); the browser test will be skipped" >&2
else
  echo "WARNING: not root or no apt-get: cannot install chromium; the browser test will be skipped" >&2
fi
exit 0
