#!/usr/bin/env bash
# Installs the system packages the test suite needs, only those missing, from Debian's
# packages: chromium (the browser test; Playwright's own browser download cannot work offline,
# its Python package drives /usr/bin/chromium), and iproute2 + nftables + iputils-ping (the
# multi-host tests: network namespaces, random loss without netem, ping).
# Never fails the build: a test whose tool is missing skips itself with a loud reason.
set -u
need=()
[ -x /usr/bin/chromium ] || need+=(chromium)
command -v ip >/dev/null 2>&1 || need+=(iproute2)
command -v nft >/dev/null 2>&1 || need+=(nftables)
command -v ping >/dev/null 2>&1 || need+=(iputils-ping)
[ ${#need[@]} -eq 0 ] && exit 0
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
  echo "installing for the test suite: ${need[*]} ..." >&2
  log=/tmp/navtest-test-deps-install.log
  if ! (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}") >"$log" 2>&1; then
    echo "WARNING: could not install ${need[*]} (see $log); the tests that need them will be skipped with the reason" >&2
  fi
else
  echo "WARNING: not root or no apt-get: cannot install ${need[*]}; the tests that need them will be skipped with the reason" >&2
fi
exit 0
